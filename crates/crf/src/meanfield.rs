//! Mean-field inference of a fully connected CRF (Krähenbühl & Koltun 2011), as the seed's Algorithm 1 and
//! CRF-RNN (Zheng et al. 2015) write it, with the backward pass through all iterations.
//!
//! Per iteration t, with `Q⁰ = softmax(−U)`:
//! message passing `M_k = K̃_k Q^{t−1}` for each kernel k, weighting `P = Σ_k W_k M_k` (per pixel, W_k an L×L
//! matrix — CRF-RNN's 1×1 convolution; Potts: `w_k I`), compatibility transform `C = μ P` (μ an L×L matrix; Potts:
//! `μ = 1 − I`), unary addition `Z = −U − C`, normalisation `Q^t = softmax(Z)`.
//! Values are stored pixel-major (n × L) inside this module; the public entry points in `lib.rs` take the planar
//! `[class][pixel]` layout.

use rayon::prelude::*;

use crate::kernel::{Kernel, KernelWorkspace};
use crate::lattice::PaddedWorkspace;
use crate::real::Real;
use crate::simd::{self, Rows};
use crate::CrfError;

mod padded;
use padded::{Energies, Marginals};

/// An L×L class matrix, with the structure that allows O(L) application recognised once.
#[derive(Debug, Clone, PartialEq)]
pub struct ClassMatrix {
    classes: usize,
    values: Vec<f64>,
    structure: Structure,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Structure {
    /// `a I`.
    Scaled(f64),
    /// `a (1 1ᵀ − I)`.
    Potts(f64),
    Full,
}

impl ClassMatrix {
    /// From row-major values.
    pub fn new(classes: usize, values: Vec<f64>) -> Result<Self, CrfError> {
        if classes == 0 {
            return Err(CrfError::Invalid("class matrix of 0 classes".into()));
        }
        if values.len() != classes * classes {
            return Err(CrfError::Invalid(format!(
                "class matrix needs {} values, has {}",
                classes * classes,
                values.len()
            )));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(CrfError::Invalid("class matrix has a non-finite value".into()));
        }
        // The f32 inference casts the matrix: a value past f32's range would become infinite there.
        if let Some(v) = values.iter().find(|v| v.abs() > f32::MAX as f64) {
            return Err(CrfError::Invalid(format!("class matrix value {v} is beyond f32's range")));
        }
        let at = |i: usize, j: usize| values[i * classes + j];
        let diag = at(0, 0);
        let off = if classes > 1 { at(0, 1) } else { 0.0 };
        let all = |f: &dyn Fn(usize, usize) -> bool| (0..classes).all(|i| (0..classes).all(|j| f(i, j)));
        let structure = if all(&|i, j| at(i, j) == if i == j { diag } else { 0.0 }) {
            Structure::Scaled(diag)
        } else if all(&|i, j| at(i, j) == if i == j { 0.0 } else { off }) {
            Structure::Potts(off)
        } else {
            Structure::Full
        };
        Ok(ClassMatrix { classes, values, structure })
    }

    /// `a I`.
    pub fn scaled_identity(classes: usize, a: f64) -> Self {
        let values = (0..classes * classes).map(|k| if k / classes == k % classes { a } else { 0.0 }).collect();
        ClassMatrix { classes, values, structure: Structure::Scaled(a) }
    }

    /// The Potts compatibility `a (1 1ᵀ − I)`: a penalty `a` for neighbours with different labels.
    pub fn potts(classes: usize, a: f64) -> Self {
        let values = (0..classes * classes).map(|k| if k / classes == k % classes { 0.0 } else { a }).collect();
        ClassMatrix { classes, values, structure: Structure::Potts(a) }
    }

    /// Row-major values.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    /// The product `self · other`, both L×L.
    fn times(&self, other: &ClassMatrix) -> Vec<f64> {
        let l = self.classes;
        let mut out = vec![0.0; l * l];
        for i in 0..l {
            for k in 0..l {
                let a = self.values[i * l + k];
                for (o, &b) in out[i * l..(i + 1) * l].iter_mut().zip(&other.values[k * l..(k + 1) * l]) {
                    *o += a * b;
                }
            }
        }
        out
    }

    /// `out = A x` (or `Aᵀ x`) for one pixel.
    fn apply<T: Real>(&self, x: &[T], out: &mut [T], transpose: bool) {
        let l = self.classes;
        match self.structure {
            Structure::Scaled(a) => {
                let a = T::from_f64(a);
                for (o, &v) in out.iter_mut().zip(x) {
                    *o = a * v;
                }
            }
            Structure::Potts(a) => {
                let a = T::from_f64(a);
                let sum = x.iter().fold(T::ZERO, |s, &v| s + v);
                for (o, &v) in out.iter_mut().zip(x) {
                    *o = a * (sum - v);
                }
            }
            Structure::Full => {
                for (i, o) in out.iter_mut().enumerate().take(l) {
                    let mut s = T::ZERO;
                    for (j, &xj) in x.iter().enumerate().take(l) {
                        let a = if transpose { self.values[j * l + i] } else { self.values[i * l + j] };
                        s += T::from_f64(a) * xj;
                    }
                    *o = s;
                }
            }
        }
    }
}

/// `out -= Σ_j x_j · column_j` for an L×L matrix stored column after column (`columns[j * L..]`): a matrix–vector
/// product as L contiguous axpys, which vectorise over the classes (the row-by-row dot products did not).
#[inline]
fn subtract_matvec<T: Real>(columns: &[T], x: &[T], out: &mut [T]) {
    match out.len() {
        23 => subtract_matvec_fixed::<T, 23>(columns, x, out),
        _ => subtract_matvec_any(columns, x, out),
    }
}

#[inline(always)]
fn subtract_matvec_fixed<T: Real, const L: usize>(columns: &[T], x: &[T], out: &mut [T]) {
    // A local accumulator with a compile-time length: unrolled, in registers.
    let mut acc = [T::ZERO; L];
    acc.copy_from_slice(&out[..L]);
    for (column, &xj) in columns.chunks_exact(L).zip(x) {
        for (a, &c) in acc.iter_mut().zip(&column[..L]) {
            *a += -(xj * c);
        }
    }
    out[..L].copy_from_slice(&acc);
}

#[inline]
fn subtract_matvec_any<T: Real>(columns: &[T], x: &[T], out: &mut [T]) {
    let l = out.len();
    for (column, &xj) in columns.chunks_exact(l).zip(x) {
        for (o, &a) in out.iter_mut().zip(column) {
            *o += -(xj * a);
        }
    }
}

/// Row-major `values` (L×L) stored column after column, in the element type.
fn column_major<T: Real>(values: &[f64], l: usize) -> Vec<T> {
    (0..l * l).map(|k| T::from_f64(values[(k % l) * l + k / l])).collect()
}

/// One pairwise term: a kernel and its class weighting `W_k`.
#[derive(Debug, Clone)]
pub struct PairwiseTerm {
    /// The kernel.
    pub kernel: Kernel,
    /// `W_k` (Potts: `w_k I`).
    pub weight: ClassMatrix,
}

/// How f32 inference stores the marginals it passes from one mean-field step to the next (up to 32 classes;
/// other class counts, f64 and [`DenseCrf::forward`]'s trace keep their element type).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MarginalStorage {
    /// IEEE binary16, computed in f32: half the memory traffic, 14–18 % less time per inference at 640×480. On the
    /// TUM frame of the comparison with pydensecrf (23 labels, 5 / 10 iterations) 2 / 1 labels of 307 200 differ
    /// from pydensecrf's, and the marginals by 3.5 / 6.0·10⁻⁷ on average but by up to 2.5 / 1.5·10⁻³ where two
    /// labels nearly tie: mean field with strong kernels amplifies any rounding there (with f32 storage, 0 labels
    /// and at most 8.6 / 13·10⁻⁶).
    #[default]
    Half,
    /// f32: pydensecrf's marginals to float rounding.
    Single,
}

/// An element type for the marginals between f32 inference steps ([`MarginalStorage`]).
trait StoredMarginal: Copy + Default {
    /// Values per pixel for `classes` classes.
    fn row_len(classes: usize) -> usize;
    /// The marginals as a step reads them.
    fn rows(q: &[Self], classes: usize) -> Rows<'_>;
    /// The marginals as a step writes them.
    fn marginals(q: &mut [Self]) -> Marginals<'_>;
}

impl StoredMarginal for f32 {
    fn row_len(classes: usize) -> usize {
        classes
    }
    fn rows(values: &[f32], classes: usize) -> Rows<'_> {
        Rows::F32 { values, classes }
    }
    fn marginals(q: &mut [f32]) -> Marginals<'_> {
        Marginals::Interleaved(q)
    }
}

/// Binary16 bits, each row whole vectors.
impl StoredMarginal for u16 {
    fn row_len(classes: usize) -> usize {
        simd::half::row_len_for(classes)
    }
    fn rows(q: &[u16], _: usize) -> Rows<'_> {
        Rows::Half(q)
    }
    fn marginals(q: &mut [u16]) -> Marginals<'_> {
        Marginals::Half(q)
    }
}

/// A fully connected CRF over n pixels and L classes.
#[derive(Debug, Clone)]
pub struct DenseCrf {
    classes: usize,
    pixels: usize,
    terms: Vec<PairwiseTerm>,
    compatibility: ClassMatrix,
    storage: MarginalStorage,
}

/// The marginals after each iteration, kept for the backward pass.
#[derive(Debug, Clone)]
pub struct MeanFieldTrace<T> {
    /// `Q⁰ … Q^T`, each n × L (pixel-major); never empty when made by [`DenseCrf::forward`].
    pub q: Vec<Vec<T>>,
}

impl<T> MeanFieldTrace<T> {
    /// The final marginals `Q^T` (empty for an empty trace).
    pub fn last(&self) -> &[T] {
        self.q.last().map_or(&[], |q| q)
    }
}

/// Gradients of a loss with respect to the CRF's inputs and parameters.
#[derive(Debug, Clone)]
pub struct CrfGradients<T> {
    /// ∂L/∂U, n × L (pixel-major).
    pub unary: Vec<T>,
    /// ∂L/∂W_k, row-major L×L per term.
    pub weights: Vec<Vec<f64>>,
    /// ∂L/∂μ, row-major L×L.
    pub compatibility: Vec<f64>,
}

impl DenseCrf {
    /// A CRF with the given terms and compatibility.
    pub fn new(classes: usize, terms: Vec<PairwiseTerm>, compatibility: ClassMatrix) -> Result<Self, CrfError> {
        if classes == 0 {
            return Err(CrfError::Invalid("a CRF needs at least one label".into()));
        }
        let pixels = terms.first().map_or(0, |t| t.kernel.len());
        if terms.iter().any(|t| t.kernel.len() != pixels || t.weight.classes != classes)
            || compatibility.classes != classes
        {
            return Err(CrfError::Invalid("pairwise terms disagree in pixels or classes".into()));
        }
        Ok(DenseCrf { classes, pixels, terms, compatibility, storage: MarginalStorage::default() })
    }

    /// The same CRF with inference storing its marginals between steps as `storage` says.
    pub fn with_marginal_storage(mut self, storage: MarginalStorage) -> Self {
        self.storage = storage;
        self
    }

    /// How inference stores the marginals between steps.
    pub fn marginal_storage(&self) -> MarginalStorage {
        self.storage
    }

    /// Number of labels.
    pub fn classes(&self) -> usize {
        self.classes
    }

    /// Number of pixels (0 without pairwise terms: then any size is accepted).
    pub fn pixels(&self) -> usize {
        self.pixels
    }

    /// The terms.
    pub fn terms(&self) -> &[PairwiseTerm] {
        &self.terms
    }

    /// The compatibility matrix μ.
    pub fn compatibility(&self) -> &ClassMatrix {
        &self.compatibility
    }

    /// Checks the energies' length and values; `planar` says their layout (`[label][pixel]`, else
    /// `[pixel][label]`), for the position a non-finite value is reported at.
    fn check_unary<T: Real>(&self, unary: &[T], planar: bool) -> Result<(), CrfError> {
        let l = self.classes;
        if !unary.len().is_multiple_of(l) || (self.pixels > 0 && unary.len() != self.pixels * l) {
            return Err(CrfError::Invalid(format!(
                "unary has {} values; expected {} pixels × {l} labels",
                unary.len(),
                self.pixels
            )));
        }
        if let Some(i) = crate::real::first_non_finite(unary) {
            let n = unary.len() / l;
            let (pixel, label) = if planar { (i % n, i / n) } else { (i / l, i % l) };
            return Err(CrfError::Invalid(format!("unary of pixel {pixel} label {label} is not finite")));
        }
        Ok(())
    }

    /// The messages `M_k = K̃_k Q` of every term, into `messages`.
    fn messages_into<T: Real>(&self, q: &[T], messages: &mut [Vec<T>], workspace: &mut KernelWorkspace<T>) {
        for (term, m) in self.terms.iter().zip(messages.iter_mut()) {
            m.resize(q.len(), T::ZERO);
            term.kernel.apply_into(q, self.classes, false, m, workspace);
        }
    }

    /// `P = Σ_k W_k M_k` for pixel i, into `p`.
    fn weighted_messages<T: Real>(&self, messages: &[Vec<T>], i: usize, p: &mut [T], tmp: &mut [T]) {
        let l = self.classes;
        p.fill(T::ZERO);
        for (term, m) in self.terms.iter().zip(messages) {
            term.weight.apply(&m[i * l..(i + 1) * l], tmp, false);
            for (a, &b) in p.iter_mut().zip(tmp.iter()) {
                *a += b;
            }
        }
    }

    /// Runs `iterations` mean-field steps from `unary` (n × L energies, pixel-major); returns every Q.
    pub fn forward<T: Real>(&self, unary: &[T], iterations: usize) -> Result<MeanFieldTrace<T>, CrfError> {
        self.check_unary(unary, false)?;
        let mut qs = Vec::with_capacity(iterations + 1);
        let mut q = initial_marginals(unary, self.classes);
        let mut state = IterationState::new(self.terms.len());
        for _ in 0..iterations {
            let mut next = vec![T::ZERO; unary.len()];
            self.step(unary, &q, &mut next, &mut state);
            qs.push(std::mem::replace(&mut q, next));
        }
        qs.push(q);
        Ok(MeanFieldTrace { q: qs })
    }

    /// The marginals after `iterations` steps, keeping only two buffers (inference without a backward pass).
    pub fn marginals<T: Real>(&self, unary: &[T], iterations: usize) -> Result<Vec<T>, CrfError> {
        self.check_unary(unary, false)?;
        if self.classes <= 32 {
            let mut q = vec![T::ZERO; unary.len()];
            if let (Some(u), Some(out)) = (T::as_f32(unary), T::as_f32_mut(&mut q)) {
                // Interleaved energies are read as they are: eight pixels' rows are one contiguous stream already
                // (their transposes in each step cost less than a reorder's scattered stores).
                self.padded_inference(Energies::Interleaved(u), iterations, Marginals::Interleaved(out));
                return Ok(q);
            }
        }
        let mut q = initial_marginals(unary, self.classes);
        let mut next = vec![T::ZERO; unary.len()];
        let mut state = IterationState::new(self.terms.len());
        for _ in 0..iterations {
            self.step(unary, &q, &mut next, &mut state);
            std::mem::swap(&mut q, &mut next);
        }
        Ok(q)
    }

    /// Mean-field inference from planar f32 energies (L × n, the layout of [`crate::infer`]): the marginals after
    /// `iterations` steps, planar, and each pixel's most probable label. Up to 32 classes the steps read the
    /// energies reordered once into blocks of eight pixels, and the last one writes planar marginals and labels
    /// directly.
    pub fn infer_planar(&self, unary: &[f32], iterations: usize) -> Result<(Vec<f32>, Vec<i32>), CrfError> {
        self.check_unary(unary, true)?;
        let l = self.classes;
        let n = unary.len() / l;
        if l > 32 {
            let q = self.marginals(&crate::planar_to_interleaved(unary, l), iterations)?;
            let labels = q.par_chunks(l).map(simd::argmax).collect();
            return Ok((crate::interleaved_to_planar(&q, l), labels));
        }
        let (mut q_planar, mut labels) = (vec![0f32; unary.len()], vec![0i32; n]);
        let blocked = padded::blocked_energies(unary, l);
        let last = Marginals::Planar { q: &mut q_planar, labels: &mut labels };
        self.padded_inference(Energies::Blocked(&blocked), iterations, last);
        Ok((q_planar, labels))
    }

    /// The f32 steps for at most 32 classes: `Q⁰ = softmax(−U)`, then `iterations` steps, the last one (or `Q⁰`)
    /// into `last`; the marginals between steps stored as [`MarginalStorage`] says.
    fn padded_inference(&self, unary: Energies<'_>, iterations: usize, last: Marginals<'_>) {
        let pixels = last.pixels(self.classes);
        match self.storage {
            MarginalStorage::Half => self.padded_steps::<u16>(unary, iterations, pixels, last),
            MarginalStorage::Single => self.padded_steps::<f32>(unary, iterations, pixels, last),
        }
    }

    /// [`DenseCrf::padded_inference`] with the marginals between steps stored as `E`.
    fn padded_steps<E: StoredMarginal>(&self, unary: Energies<'_>, iterations: usize, pixels: usize, last: Marginals) {
        let l = self.classes;
        let mut padded = Vec::new();
        let mut step =
            |q: Option<&[E]>, out: Marginals<'_>| self.padded_step(unary, q.map(|q| E::rows(q, l)), out, &mut padded);
        if iterations == 0 {
            step(None, last);
            return;
        }
        let len = pixels * E::row_len(l);
        let mut q = vec![E::default(); len];
        step(None, E::marginals(&mut q));
        let mut next = vec![E::default(); if iterations > 1 { len } else { 0 }];
        for _ in 1..iterations {
            step(Some(&q), E::marginals(&mut next));
            std::mem::swap(&mut q, &mut next);
        }
        step(Some(&q), last);
    }

    /// [`DenseCrf::step_padded`] with the vector count for the classes; false (nothing done) above 32 classes.
    fn padded_step(
        &self,
        unary: Energies<'_>,
        q: Option<Rows<'_>>,
        out: Marginals<'_>,
        workspaces: &mut Vec<PaddedWorkspace>,
    ) -> bool {
        match self.classes.div_ceil(8) {
            1 => self.step_padded::<1>(unary, q, out, workspaces),
            2 => self.step_padded::<2>(unary, q, out, workspaces),
            3 => self.step_padded::<3>(unary, q, out, workspaces),
            4 => self.step_padded::<4>(unary, q, out, workspaces),
            _ => return false,
        }
        true
    }

    /// One mean-field step from `q` into `next`: message passing, then one fused pass per pixel for weighting,
    /// compatibility, unary and softmax.
    fn step<T: Real>(&self, unary: &[T], q: &[T], next: &mut [T], state: &mut IterationState<T>) {
        let l = self.classes;
        if let (Some(unary), Some(q), Some(next)) = (T::as_f32(unary), T::as_f32(q), T::as_f32_mut(next)) {
            let (unary, next) = (Energies::Interleaved(unary), Marginals::Interleaved(next));
            if self.padded_step(unary, Some(Rows::F32 { values: q, classes: l }), next, &mut state.padded) {
                return;
            }
        }
        // Splat and blur each kernel; the slices happen below, pixel by pixel, where the messages are consumed.
        state.workspaces.resize_with(self.terms.len(), KernelWorkspace::default);
        for (term, workspace) in self.terms.iter().zip(state.workspaces.iter_mut()) {
            term.kernel.prepare(q, l, workspace);
        }
        let workspaces = &state.workspaces;
        // Potts model with scalar kernel weights (pydensecrf's, and every CRF before training): O(L) per pixel.
        let scalar_weights: Option<Vec<T>> = self
            .terms
            .iter()
            .map(|t| match t.weight.structure {
                Structure::Scaled(w) => Some(T::from_f64(w)),
                _ => None,
            })
            .collect();
        let potts = match self.compatibility.structure {
            Structure::Potts(a) => Some(T::from_f64(a)),
            _ => None,
        };
        // Otherwise (learned matrices, CRF-RNN): C = μ Σ_k W_k M_k = Σ_k (μ W_k) M_k, one L×L product per term and
        // pixel instead of two, with the products formed once per step.
        let combined: Vec<Vec<T>> = match (&scalar_weights, potts) {
            (Some(_), Some(_)) => Vec::new(),
            _ => self.terms.iter().map(|t| column_major(&self.compatibility.times(&t.weight), l)).collect(),
        };
        let update =
            Update { unary, q, workspaces, scalar_weights: scalar_weights.as_deref(), potts, combined: &combined };
        let pixels = next.par_chunks_mut(l).with_min_len(512).enumerate();
        // The MINC class count gets its own compiled copy (fixed loop bounds: unrolled, in registers).
        match l {
            23 => {
                pixels.for_each_init(|| vec![T::ZERO; 2 * l], |s, (i, z)| self.update_pixel::<T, 23>(&update, i, z, s))
            }
            _ => pixels.for_each_init(|| vec![T::ZERO; 2 * l], |s, (i, z)| self.update_pixel::<T, 0>(&update, i, z, s)),
        }
    }

    /// Pixel i of a mean-field step: its messages, weighting, compatibility, unary and softmax, into `z_i`.
    #[inline(always)]
    fn update_pixel<T: Real, const C: usize>(&self, u: &Update<'_, T>, i: usize, z_i: &mut [T], scratch: &mut [T]) {
        if C == 0 {
            let (p, m) = scratch.split_at_mut(self.classes);
            self.update_pixel_in::<T, C>(u, i, z_i, p, m);
        } else {
            // Locals the compiler can tell apart from the images (with slices the unrolled loops stayed scalar).
            let (mut p, mut m, mut z) = ([T::ZERO; C], [T::ZERO; C], [T::ZERO; C]);
            self.update_pixel_in::<T, C>(u, i, &mut z, &mut p, &mut m);
            z_i.copy_from_slice(&z);
        }
    }

    #[inline(always)]
    fn update_pixel_in<T: Real, const C: usize>(
        &self,
        u: &Update<'_, T>,
        i: usize,
        z_i: &mut [T],
        p: &mut [T],
        m: &mut [T],
    ) {
        let l = if C == 0 { self.classes } else { C };
        let u_i = &u.unary[i * l..(i + 1) * l];
        let terms = self.terms.iter().zip(u.workspaces);
        match (u.scalar_weights, u.potts) {
            (Some(w), Some(a)) => {
                p.fill(T::ZERO);
                for ((term, workspace), &w_k) in terms.zip(w) {
                    term.kernel.message::<T, C>(workspace, u.q, i, m);
                    for (pv, &mv) in p.iter_mut().zip(m.iter()) {
                        *pv += w_k * mv;
                    }
                }
                let sum = T::sum(p);
                for ((zv, &pv), &uv) in z_i.iter_mut().zip(p.iter()).zip(u_i) {
                    *zv = -uv - a * (sum - pv);
                }
            }
            _ => {
                for (zv, &uv) in z_i.iter_mut().zip(u_i) {
                    *zv = -uv;
                }
                for ((term, workspace), columns) in terms.zip(u.combined) {
                    term.kernel.message::<T, C>(workspace, u.q, i, m);
                    subtract_matvec(columns, m, z_i);
                }
            }
        }
        T::softmax(z_i);
    }

    /// Backpropagates `grad_q` (∂L/∂Q^T, n × L) through all iterations of `trace` (from [`DenseCrf::forward`] of
    /// this CRF). A trace or gradient of other sizes is an error.
    pub fn backward<T: Real>(&self, trace: &MeanFieldTrace<T>, grad_q: &[T]) -> Result<CrfGradients<T>, CrfError> {
        let l = self.classes;
        let expected = if self.pixels > 0 { self.pixels * l } else { grad_q.len() };
        if grad_q.len() != expected || !grad_q.len().is_multiple_of(l) {
            return Err(CrfError::Invalid(format!(
                "gradient has {} values; expected {} pixels × {l} labels",
                grad_q.len(),
                self.pixels
            )));
        }
        if trace.q.is_empty() || trace.q.iter().any(|q| q.len() != grad_q.len()) {
            return Err(CrfError::Invalid(format!(
                "trace of {} marginals does not match a gradient of {} values",
                trace.q.len(),
                grad_q.len()
            )));
        }
        let n = grad_q.len() / l;
        let mut grad_unary = vec![T::ZERO; grad_q.len()];
        let mut grad_weights = vec![vec![0.0f64; l * l]; self.terms.len()];
        let mut grad_compat = vec![0.0f64; l * l];
        let mut g = grad_q.to_vec();
        let mut messages: Vec<Vec<T>> = vec![Vec::new(); self.terms.len()];
        let mut workspace = KernelWorkspace::default();
        let mut dp = vec![T::ZERO; grad_q.len()];
        let mut dm = vec![T::ZERO; grad_q.len()];
        let mut back = vec![T::ZERO; grad_q.len()];
        for t in (1..trace.q.len()).rev() {
            let (q_t, q_prev) = (&trace.q[t], &trace.q[t - 1]);
            let dz = softmax_backward(q_t, &g, l);
            for (gu, &d) in grad_unary.iter_mut().zip(&dz) {
                *gu = *gu - d;
            }
            // Recompute this iteration's messages rather than storing them all (memory: n × L per kernel).
            self.messages_into(q_prev, &mut messages, &mut workspace);
            // dC = −dZ; dμ = Σ_i dc_i p_iᵀ; dP = μᵀ dC.
            let compat_grad = dp
                .par_chunks_mut(l)
                .with_min_len(256)
                .enumerate()
                .fold(
                    || (vec![T::ZERO; l * l], vec![T::ZERO; 3 * l]),
                    |(mut acc, mut scratch), (i, dp_i)| {
                        let (dc, rest) = scratch.split_at_mut(l);
                        let (p, tmp) = rest.split_at_mut(l);
                        for (c, &d) in dc.iter_mut().zip(&dz[i * l..(i + 1) * l]) {
                            *c = -d;
                        }
                        self.weighted_messages(&messages, i, p, tmp);
                        outer_add(&mut acc, dc, p);
                        self.compatibility.apply(dc, dp_i, true);
                        (acc, scratch)
                    },
                )
                .map(|(acc, _)| widen(&acc))
                .reduce(|| vec![0.0f64; l * l], add_matrices);
            add_into(&mut grad_compat, &compat_grad);
            // dW_k = Σ_i dp_i m_k,iᵀ; dM_k = W_kᵀ dP; dQ^{t−1} = Σ_k K̃_kᵀ dM_k.
            let mut g_prev = vec![T::ZERO; g.len()];
            for (k, (term, m)) in self.terms.iter().zip(&messages).enumerate() {
                let weight_grad = dm
                    .par_chunks_mut(l)
                    .with_min_len(256)
                    .enumerate()
                    .fold(
                        || vec![T::ZERO; l * l],
                        |mut acc, (i, dm_i)| {
                            let dp_i = &dp[i * l..(i + 1) * l];
                            outer_add(&mut acc, dp_i, &m[i * l..(i + 1) * l]);
                            term.weight.apply(dp_i, dm_i, true);
                            acc
                        },
                    )
                    .map(|acc| widen(&acc))
                    .reduce(|| vec![0.0f64; l * l], add_matrices);
                add_into(&mut grad_weights[k], &weight_grad);
                term.kernel.apply_into(&dm, l, true, &mut back, &mut workspace);
                for (a, &b) in g_prev.iter_mut().zip(&back) {
                    *a += b;
                }
            }
            g = g_prev;
        }
        debug_assert_eq!(g.len(), n * l);
        // Q⁰ = softmax(−U).
        let dz = softmax_backward(&trace.q[0], &g, l);
        for (gu, &d) in grad_unary.iter_mut().zip(&dz) {
            *gu = *gu - d;
        }
        Ok(CrfGradients { unary: grad_unary, weights: grad_weights, compatibility: grad_compat })
    }
}

fn add_matrices(mut a: Vec<f64>, b: Vec<f64>) -> Vec<f64> {
    add_into(&mut a, &b);
    a
}

fn add_into(a: &mut [f64], b: &[f64]) {
    for (x, &y) in a.iter_mut().zip(b) {
        *x += y;
    }
}

/// What every pixel of one mean-field step reads.
struct Update<'a, T> {
    unary: &'a [T],
    q: &'a [T],
    workspaces: &'a [KernelWorkspace<T>],
    /// The terms' weights when all are scalar.
    scalar_weights: Option<&'a [T]>,
    /// μ's off-diagonal value when μ is Potts.
    potts: Option<T>,
    /// Otherwise the products μ W_k, column-major.
    combined: &'a [Vec<T>],
}

/// Buffers reused across mean-field steps.
struct IterationState<T> {
    /// One per term: both kernels' blurred lattices are needed at once.
    workspaces: Vec<KernelWorkspace<T>>,
    /// The same for the padded f32 step.
    padded: Vec<PaddedWorkspace>,
}

impl<T: Real> IterationState<T> {
    fn new(terms: usize) -> Self {
        IterationState { workspaces: (0..terms).map(|_| KernelWorkspace::default()).collect(), padded: Vec::new() }
    }
}

/// `Q⁰ = softmax(−U)`.
fn initial_marginals<T: Real>(unary: &[T], classes: usize) -> Vec<T> {
    let mut q = vec![T::ZERO; unary.len()];
    q.par_chunks_mut(classes).with_min_len(512).zip(unary.par_chunks(classes)).for_each(|(row, u)| {
        for (a, &b) in row.iter_mut().zip(u) {
            *a = -b;
        }
        T::softmax(row);
    });
    q
}

/// ∂L/∂z of `q = softmax(z)` per pixel: `q ⊙ (g − ⟨g, q⟩)`.
fn softmax_backward<T: Real>(q: &[T], g: &[T], classes: usize) -> Vec<T> {
    let mut out = vec![T::ZERO; q.len()];
    out.par_chunks_mut(classes).with_min_len(512).enumerate().for_each(|(i, o)| {
        let (q_i, g_i) = (&q[i * classes..(i + 1) * classes], &g[i * classes..(i + 1) * classes]);
        let dot = q_i.iter().zip(g_i).fold(T::ZERO, |s, (&a, &b)| s + a * b);
        for ((o, &qv), &gv) in o.iter_mut().zip(q_i).zip(g_i) {
            *o = qv * (gv - dot);
        }
    });
    out
}

/// `a += x yᵀ` (row-major L×L) in the element type: rayon folds it over a few hundred pixels per task before the
/// partial sums are added in f64 ([`widen`]), which keeps f32 accumulation errors small while the inner loop runs at
/// full SIMD width (f64 accumulation per pixel made the backward pass twice as slow).
fn outer_add<T: Real>(a: &mut [T], x: &[T], y: &[T]) {
    let l = x.len();
    for (row, &xi) in a.chunks_exact_mut(l).zip(x) {
        for (v, &yj) in row.iter_mut().zip(y) {
            *v += xi * yj;
        }
    }
}

fn widen<T: Real>(v: &[T]) -> Vec<f64> {
    v.iter().map(|x| x.to_f64()).collect()
}
