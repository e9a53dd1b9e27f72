//! Per-voxel class distributions and their recursive Bayesian update in log space (the seed's eq. 4).

use crate::config::{FusionConfig, FusionRule, SemanticStorage};
use crate::grid::BLOCK_VOXELS;

/// Marks a voxel without a distribution in [`BlockSemantics::slot`].
const NO_SLOT: u16 = u16::MAX;
/// Quantisation step of [`SemanticStorage::Quantised`], nats.
const QUANTUM: f32 = 1.0 / 8.0;
/// Smallest probability of [`FusionRule::Plain`], so that a zero from a segmenter stays a finite log.
const PLAIN_MIN_PROBABILITY: f32 = 1e-12;

/// The distributions of the voxels of one block that have received material observations: a slot per such voxel,
/// so memory follows the observed surface, not the truncation band.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockSemantics {
    classes: usize,
    slot: Box<[u16; BLOCK_VOXELS]>,
    /// Voxel index of each slot.
    voxels: Vec<u16>,
    /// Keyframes that observed each slot (net of removals).
    observations: Vec<u16>,
    values: Values,
}

#[derive(Debug, Clone, PartialEq)]
enum Values {
    /// Unnormalised log-likelihood sums, `classes` per slot.
    Full(Vec<f32>),
    /// Quantised normalised negative log-probabilities, `classes` per slot.
    Quantised(Vec<u8>),
}

impl BlockSemantics {
    /// Empty distributions of `classes` classes in `storage`.
    pub fn new(classes: usize, storage: SemanticStorage) -> Self {
        let values = match storage {
            SemanticStorage::Full => Values::Full(Vec::new()),
            SemanticStorage::Quantised => Values::Quantised(Vec::new()),
        };
        BlockSemantics {
            classes,
            slot: Box::new([NO_SLOT; BLOCK_VOXELS]),
            voxels: Vec::new(),
            observations: Vec::new(),
            values,
        }
    }

    /// Number of classes.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// The storage in use.
    pub fn storage(&self) -> SemanticStorage {
        match self.values {
            Values::Full(_) => SemanticStorage::Full,
            Values::Quantised(_) => SemanticStorage::Quantised,
        }
    }

    /// Whether voxel `i` has a distribution.
    pub fn has(&self, i: usize) -> bool {
        self.slot[i] != NO_SLOT && self.observations[self.slot[i] as usize] > 0
    }

    /// Whether voxel `i` has a slot (possibly with every observation removed).
    pub(crate) fn has_slot(&self, i: usize) -> bool {
        self.slot[i] != NO_SLOT
    }

    /// Replaces the distribution of voxel `i` (which must have one) by normalised log-probabilities `logs`.
    pub(crate) fn set_log_probabilities(&mut self, i: usize, logs: &[f32]) {
        if !self.has_slot(i) {
            return;
        }
        let (s, l) = (self.slot[i] as usize, self.classes);
        match &mut self.values {
            Values::Full(v) => v[s * l..(s + 1) * l].copy_from_slice(&logs[..l]),
            Values::Quantised(v) => {
                let max = logs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                for (q, &x) in v[s * l..(s + 1) * l].iter_mut().zip(logs) {
                    *q = (-(x - max) / QUANTUM).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    /// Keyframes that observed voxel `i`.
    pub fn observations(&self, i: usize) -> u16 {
        match self.slot[i] {
            NO_SLOT => 0,
            s => self.observations[s as usize],
        }
    }

    /// Voxels with a distribution.
    pub fn voxels(&self) -> impl Iterator<Item = usize> + '_ {
        self.voxels.iter().map(|&v| v as usize).filter(|&v| self.has(v))
    }

    /// Log-probabilities of voxel `i` (normalised), when it has a distribution.
    pub fn log_probabilities(&self, i: usize) -> Option<Vec<f32>> {
        if !self.has(i) {
            return None;
        }
        let s = self.slot[i] as usize;
        let l = self.classes;
        let mut logs: Vec<f32> = match &self.values {
            Values::Full(v) => v[s * l..(s + 1) * l].to_vec(),
            Values::Quantised(v) => v[s * l..(s + 1) * l].iter().map(|&q| -(q as f32) * QUANTUM).collect(),
        };
        normalise_logs(&mut logs);
        Some(logs)
    }

    /// Most probable class of voxel `i` and its probability (no allocation: ray casting and meshing call this for
    /// every neighbour of every hit).
    pub fn best(&self, i: usize) -> Option<(u8, f32)> {
        if !self.has(i) {
            return None;
        }
        let (s, l) = (self.slot[i] as usize, self.classes);
        let best_of = |values: &mut dyn Iterator<Item = f32>| {
            let mut best = (0usize, f32::NEG_INFINITY);
            let mut logs = [0.0f32; 256];
            for (c, v) in values.enumerate() {
                logs[c] = v;
                if v > best.1 {
                    best = (c, v);
                }
            }
            // p(best) = 1 / Σ exp(x_c − x_best).
            let sum: f32 = logs[..l].iter().map(|&x| (x - best.1).exp()).sum();
            (best.0 as u8, 1.0 / sum)
        };
        Some(match &self.values {
            Values::Full(v) => best_of(&mut v[s * l..(s + 1) * l].iter().copied()),
            Values::Quantised(v) => best_of(&mut v[s * l..(s + 1) * l].iter().map(|&q| -(q as f32) * QUANTUM)),
        })
    }

    /// Adds (`sign` = 1) or removes (`sign` = −1) one observation `contribution` (log-likelihoods from
    /// [`contribution`]) of voxel `i`.
    pub fn apply(&mut self, i: usize, contribution: &[f32], sign: f32) {
        let l = self.classes;
        if self.slot[i] == NO_SLOT {
            if sign < 0.0 {
                return;
            }
            self.slot[i] = self.voxels.len() as u16;
            self.voxels.push(i as u16);
            self.observations.push(0);
            match &mut self.values {
                Values::Full(v) => v.resize(v.len() + l, 0.0),
                Values::Quantised(v) => v.resize(v.len() + l, 0),
            }
        }
        let s = self.slot[i] as usize;
        let obs = &mut self.observations[s];
        *obs = if sign > 0.0 { obs.saturating_add(1) } else { obs.saturating_sub(1) };
        match &mut self.values {
            Values::Full(v) => {
                for (a, &c) in v[s * l..(s + 1) * l].iter_mut().zip(contribution) {
                    *a += sign * c;
                }
            }
            Values::Quantised(v) => {
                // At most 255 classes (checked by the map): a stack buffer instead of an allocation per update.
                let mut logs = [0.0f32; 256];
                for ((x, &q), &c) in logs.iter_mut().zip(&v[s * l..(s + 1) * l]).zip(contribution) {
                    *x = -(q as f32) * QUANTUM + sign * c;
                }
                let max = logs[..l].iter().copied().fold(f32::NEG_INFINITY, f32::max);
                for (q, &x) in v[s * l..(s + 1) * l].iter_mut().zip(&logs[..l]) {
                    *q = (-(x - max) / QUANTUM).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    /// Bytes held (for memory figures).
    pub fn heap_bytes(&self) -> usize {
        let values = match &self.values {
            Values::Full(v) => v.capacity() * 4,
            Values::Quantised(v) => v.capacity(),
        };
        std::mem::size_of::<Self>() + BLOCK_VOXELS * 2 + self.voxels.capacity() * 4 + values
    }

    /// Raw parts for serialisation: (voxel, observations, values as f32) per slot.
    pub(crate) fn raw_slots(&self) -> impl Iterator<Item = (u16, u16, Vec<f32>)> + '_ {
        let l = self.classes;
        self.voxels.iter().enumerate().map(move |(s, &v)| {
            let values = match &self.values {
                Values::Full(x) => x[s * l..(s + 1) * l].to_vec(),
                Values::Quantised(x) => x[s * l..(s + 1) * l].iter().map(|&q| -(q as f32) * QUANTUM).collect(),
            };
            (v, self.observations[s], values)
        })
    }

    /// Restores one slot written by [`Self::raw_slots`].
    pub(crate) fn restore_slot(&mut self, voxel: usize, observations: u16, values: &[f32]) {
        let l = self.classes;
        self.slot[voxel] = self.voxels.len() as u16;
        self.voxels.push(voxel as u16);
        self.observations.push(observations);
        match &mut self.values {
            Values::Full(v) => v.extend_from_slice(&values[..l]),
            Values::Quantised(v) => {
                v.extend(values[..l].iter().map(|&x| (-x / QUANTUM).round().clamp(0.0, 255.0) as u8))
            }
        }
    }
}

/// Subtracts the log-sum-exp, so the values are log-probabilities.
pub fn normalise_logs(logs: &mut [f32]) {
    let max = logs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logs.iter().map(|&x| (x - max).exp()).sum();
    let z = max + sum.ln();
    logs.iter_mut().for_each(|x| *x -= z);
}

/// The log-likelihood factor one keyframe contributes to a voxel, from the mean of its pixel probabilities in
/// that voxel, by `config.rule`.
pub fn contribution(mean_probabilities: &[f32], config: &FusionConfig) -> Vec<f32> {
    let mut out = vec![0.0; mean_probabilities.len()];
    contribution_into(mean_probabilities, config, &mut out);
    out
}

/// [`contribution`] into a caller's buffer (fusion runs it once per voxel and keyframe).
pub fn contribution_into(mean_probabilities: &[f32], config: &FusionConfig, out: &mut [f32]) {
    match config.rule {
        FusionRule::Plain => {
            for (o, &p) in out.iter_mut().zip(mean_probabilities) {
                *o = p.max(PLAIN_MIN_PROBABILITY).ln();
            }
        }
        FusionRule::Calibrated => {
            // Floor, renormalise, temper: p' = (max(p, ε) / Σ)^α.
            let sum: f32 = mean_probabilities.iter().map(|&p| p.max(config.floor)).sum();
            for (o, &p) in out.iter_mut().zip(mean_probabilities) {
                *o = config.exponent * (p.max(config.floor).max(PLAIN_MIN_PROBABILITY) / sum).ln();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plain() -> FusionConfig {
        FusionConfig { rule: FusionRule::Plain, ..FusionConfig::default() }
    }

    fn probabilities(s: &BlockSemantics, i: usize) -> Vec<f32> {
        s.log_probabilities(i).unwrap().iter().map(|l| l.exp()).collect()
    }

    #[test]
    fn plain_update_is_the_normalised_product() {
        // Hand-computed: prior-free product of (0.6, 0.3, 0.1) and (0.2, 0.5, 0.3) is (0.12, 0.15, 0.03) / 0.30.
        let mut s = BlockSemantics::new(3, SemanticStorage::Full);
        s.apply(5, &contribution(&[0.6, 0.3, 0.1], &plain()), 1.0);
        s.apply(5, &contribution(&[0.2, 0.5, 0.3], &plain()), 1.0);
        let p = probabilities(&s, 5);
        for (a, b) in p.iter().zip([0.4, 0.5, 0.1]) {
            assert!((a - b).abs() < 1e-6, "{p:?}");
        }
        assert_eq!(s.best(5).unwrap().0, 1);
        assert_eq!(s.observations(5), 2);
    }

    #[test]
    fn removal_undoes_an_observation() {
        let mut s = BlockSemantics::new(3, SemanticStorage::Full);
        let a = contribution(&[0.6, 0.3, 0.1], &plain());
        let b = contribution(&[0.1, 0.1, 0.8], &plain());
        s.apply(0, &a, 1.0);
        let before = probabilities(&s, 0);
        s.apply(0, &b, 1.0);
        s.apply(0, &b, -1.0);
        for (x, y) in probabilities(&s, 0).iter().zip(&before) {
            assert!((x - y).abs() < 1e-6);
        }
        s.apply(0, &a, -1.0);
        assert!(!s.has(0));
    }

    #[test]
    fn repeated_observations_converge_to_their_argmax() {
        for storage in [SemanticStorage::Full, SemanticStorage::Quantised] {
            let mut s = BlockSemantics::new(3, storage);
            let c = contribution(&[0.5, 0.3, 0.2], &FusionConfig { exponent: 0.5, ..FusionConfig::default() });
            let mut last = 0.0;
            for _ in 0..40 {
                s.apply(1, &c, 1.0);
                let (best, p) = s.best(1).unwrap();
                assert_eq!(best, 0);
                assert!(p >= last - 1e-3, "{storage:?}: confidence fell from {last} to {p}");
                last = p;
            }
            assert!(last > 0.99, "{storage:?}: {last}");
        }
    }

    #[test]
    fn calibrated_floor_keeps_a_confident_mistake_from_vetoing() {
        // Six views say class 0 with 0.7; one says class 1 with probability 1 and class 0 with 0. Calibrated:
        // 6 ln(0.7/1.01) + ln(0.01/1.02) = −6.83 for class 0 against 6 ln(0.3/1.01) + ln(1/1.02) = −7.30.
        let mut views = vec![[0.7, 0.3, 0.0]; 6];
        views.push([0.0, 1.0, 0.0]);
        let run = |config: &FusionConfig| {
            let mut s = BlockSemantics::new(3, SemanticStorage::Full);
            views.iter().for_each(|v| s.apply(0, &contribution(v, config), 1.0));
            s.best(0).unwrap().0
        };
        assert_eq!(run(&plain()), 1, "the plain product lets one zero veto class 0");
        assert_eq!(run(&FusionConfig::default()), 0);
    }

    #[test]
    fn tempering_is_less_confident_than_plain() {
        let tempered = FusionConfig { exponent: 0.5, ..FusionConfig::default() };
        let mut plain_s = BlockSemantics::new(3, SemanticStorage::Full);
        let mut cal = BlockSemantics::new(3, SemanticStorage::Full);
        for _ in 0..5 {
            plain_s.apply(0, &contribution(&[0.6, 0.3, 0.1], &plain()), 1.0);
            cal.apply(0, &contribution(&[0.6, 0.3, 0.1], &tempered), 1.0);
        }
        let (p, c) = (plain_s.best(0).unwrap().1, cal.best(0).unwrap().1);
        // Closed forms: plain 0.6⁵ / (0.6⁵ + 0.3⁵ + 0.1⁵); calibrated with α = 0.5 is the same with 2.5 powers.
        let closed = |k: f32| 0.6f32.powf(k) / (0.6f32.powf(k) + 0.3f32.powf(k) + 0.1f32.powf(k));
        assert!((p - closed(5.0)).abs() < 1e-5 && (c - closed(2.5)).abs() < 1e-5, "{p} {c}");
    }
}
