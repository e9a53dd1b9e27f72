//! The CRF-RNN layer's computation on host memory: T mean-field iterations per image of a batch, and the backward
//! pass to the logits, the kernel weights and the compatibility matrix. The burn operation in [`crate::crf_rnn`]
//! moves tensors here and back.

use matfusion_crf::{
    interleaved_to_planar, planar_to_interleaved, ClassMatrix, DenseCrf, DenseCrfConfig, MeanFieldTrace, PairwiseTerm,
    Real,
};
use serde::{Deserialize, Serialize};

use crate::SegmentError;

/// Settings of a CRF-RNN layer: the kernels' feature scales and normalisation, and the iteration count.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CrfRnnConfig {
    /// Kernel standard deviations, normalisation and self-message handling (the weights in it are only the
    /// initial values of the learned ones).
    pub crf: DenseCrfConfig,
    /// Mean-field iterations T (the seed: 5 in training, 5 or 10 at test time).
    pub iterations: usize,
    /// Inference only: the mean field runs on a grid `subsample` times coarser in each axis (logits and image
    /// averaged over its cells, the kernels' pixel scales divided by it), and its pairwise energies, interpolated
    /// back, correct the full-resolution logits (see [`marginals_host`]). 1: the layer as trained.
    pub subsample: usize,
}

impl Default for CrfRnnConfig {
    fn default() -> Self {
        // CRF-RNN normalises by the filtered ones and, as the seed's Algorithm 1, sends no message to self.
        let crf = DenseCrfConfig {
            normalization: matfusion_crf::Normalization::DivideByOnes,
            exclude_self: true,
            ..DenseCrfConfig::default()
        };
        CrfRnnConfig { crf, iterations: 5, subsample: 1 }
    }
}

/// Shapes of one call: batch, classes, height, width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchShape {
    /// Images in the batch.
    pub batch: usize,
    /// Classes L.
    pub classes: usize,
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
}

impl BatchShape {
    fn pixels(&self) -> usize {
        self.height * self.width
    }
}

/// The saved state of a forward pass.
#[derive(Debug)]
pub struct HostForward<T> {
    shape: BatchShape,
    crfs: Vec<DenseCrf>,
    traces: Vec<MeanFieldTrace<T>>,
}

/// Gradients of a backward pass, in the layouts of the inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct HostGradients<T> {
    /// ∂L/∂logits, [B, L, H, W].
    pub logits: Vec<T>,
    /// ∂L/∂W, [K, L, L].
    pub weights: Vec<T>,
    /// ∂L/∂μ, [L, L].
    pub compatibility: Vec<T>,
}

/// Image values (0–255 floats, [B, 3, H, W]) of batch item `b` as interleaved RGB bytes.
fn rgb_bytes<T: Real>(image: &[T], shape: &BatchShape, b: usize) -> Vec<u8> {
    let n = shape.pixels();
    let planes = &image[b * 3 * n..(b + 1) * 3 * n];
    (0..n).flat_map(|i| (0..3).map(move |c| planes[c * n + i].to_f64().round().clamp(0.0, 255.0) as u8)).collect()
}

/// Runs the layer forward: `Q = CRF(softmax(logits))` after `config.iterations` steps, [B, L, H, W], and the state
/// for [`backward_host`]. `weights` is [K = 2, L, L] (smoothness, appearance), `compatibility` [L, L].
pub fn forward_host<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
) -> Result<(Vec<T>, HostForward<T>), SegmentError> {
    let l = shape.classes;
    let mut out = Vec::with_capacity(logits.len());
    let (mut crfs, mut traces) = (Vec::with_capacity(shape.batch), Vec::with_capacity(shape.batch));
    for b in 0..shape.batch {
        let (crf, unary) = batch_crf(logits, weights, compatibility, image, shape, config, b)?;
        let trace = crf.forward(&unary, config.iterations)?;
        out.extend(interleaved_to_planar(trace.last(), l));
        crfs.push(crf);
        traces.push(trace);
    }
    Ok((out, HostForward { shape, crfs, traces }))
}

/// [`forward_host`] without the state for a backward pass (inference): only the last two marginals are kept, not
/// all `iterations + 1` of them (42 MB at 320×240 and T = 5). With `config.subsample` above 1 the mean field runs
/// on the coarser grid of [`CrfRnnConfig::subsample`].
pub fn marginals_host<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
) -> Result<Vec<T>, SegmentError> {
    let factor = config.subsample.max(1);
    let item = |b: usize| -> Result<Vec<T>, SegmentError> {
        if factor == 1 {
            let (crf, unary) = batch_crf(logits, weights, compatibility, image, shape, config, b)?;
            Ok(interleaved_to_planar(&crf.marginals(&unary, config.iterations)?, shape.classes))
        } else {
            subsampled_marginals(logits, weights, compatibility, image, shape, config, b)
        }
    };
    // One image (a camera frame) is returned as computed, without a copy into a batch buffer.
    if shape.batch == 1 {
        return item(0);
    }
    let mut out = Vec::with_capacity(logits.len());
    for b in 0..shape.batch {
        out.extend(item(b)?);
    }
    Ok(out)
}

/// Batch item b's marginals with the mean field on a grid `factor` times coarser: there
/// `Q_c = softmax(logits_c − P)` after T steps, so `P = logits_c − ln Q_c` (up to a per-cell constant, which a
/// softmax ignores) is the pairwise energy the CRF settled on. Interpolated bilinearly back to every pixel, it
/// corrects the full-resolution logits: `Q = softmax(logits − P↑)`. The network's own detail stays. Splats, slices
/// and per-pixel updates run on `factor²` times fewer pixels; the lattices keep about as many points (their cells
/// are as large in the image as before).
fn subsampled_marginals<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
    b: usize,
) -> Result<Vec<T>, SegmentError> {
    let factor = config.subsample.max(1);
    let (l, n) = (shape.classes, shape.pixels());
    let fine = Grid { width: shape.width, height: shape.height };
    let coarse = Grid { width: shape.width.div_ceil(factor), height: shape.height.div_ceil(factor) };
    let coarse_logits = cell_means(&logits[b * l * n..(b + 1) * l * n], fine, coarse, factor);
    let coarse_image = cell_means(&image[b * 3 * n..(b + 1) * 3 * n], fine, coarse, factor);
    let coarse_shape = BatchShape { batch: 1, classes: l, height: coarse.height, width: coarse.width };
    let mut coarse_config = config.clone();
    coarse_config.crf.sxy_gauss /= factor as f32;
    coarse_config.crf.sxy_bilateral /= factor as f32;
    let (crf, unary) =
        batch_crf(&coarse_logits, weights, compatibility, &coarse_image, coarse_shape, &coarse_config, 0)?;
    let q = interleaved_to_planar(&crf.marginals(&unary, config.iterations)?, l);
    let pairwise = pairwise_energies(&coarse_logits, &q);
    Ok(corrected_marginals(&logits[b * l * n..(b + 1) * l * n], &pairwise, fine, coarse, factor))
}

/// An image's size in pixels.
#[derive(Debug, Clone, Copy)]
struct Grid {
    width: usize,
    height: usize,
}

/// Planar `values` (channels × fine pixels) averaged over `factor`×`factor` cells (the last row and column of
/// cells average the pixels they cover).
fn cell_means<T: Real>(values: &[T], fine: Grid, coarse: Grid, factor: usize) -> Vec<T> {
    use rayon::prelude::*;
    let (n, m) = (fine.width * fine.height, coarse.width * coarse.height);
    let columns_in = |cx: usize| (((cx + 1) * factor).min(fine.width) - cx * factor) as f64;
    let mut out = vec![T::ZERO; values.len() / n * m];
    out.par_chunks_mut(m).zip(values.par_chunks(n)).for_each(|(cells, plane)| {
        let mut column_sums = vec![T::ZERO; fine.width];
        for (cy, row) in cells.chunks_exact_mut(coarse.width).enumerate() {
            let ys = cy * factor..((cy + 1) * factor).min(fine.height);
            let rows = ys.len() as f64;
            // The cell row's fine rows summed first (contiguous, vectorised), then each cell's columns.
            column_sums.fill(T::ZERO);
            for y in ys {
                for (s, &v) in column_sums.iter_mut().zip(&plane[y * fine.width..(y + 1) * fine.width]) {
                    *s += v;
                }
            }
            for (cx, (cell, sums)) in row.iter_mut().zip(column_sums.chunks(factor)).enumerate() {
                let total = sums.iter().fold(T::ZERO, |a, &v| a + v);
                *cell = total * T::from_f64(1.0 / (rows * columns_in(cx)));
            }
        }
    });
    out
}

/// `P = logits − ln Q` per class and cell (planar). ln Q of a class the CRF ruled out can be −∞: a floor at the
/// smallest normal f32 keeps the interpolation finite.
fn pairwise_energies<T: Real>(logits: &[T], q: &[T]) -> Vec<T> {
    let floor = f32::MIN_POSITIVE;
    let mut out = vec![T::ZERO; logits.len()];
    match (T::as_f32(logits), T::as_f32(q), T::as_f32_mut(&mut out)) {
        (Some(z), Some(p), Some(values)) => {
            // Eight at a time: one ln per class and cell (440 k at 160×120) is most of this step.
            let (z_whole, z_tail) = z.as_chunks::<8>();
            let (p_whole, p_tail) = p.as_chunks::<8>();
            let (o_whole, o_tail) = values.as_chunks_mut::<8>();
            for ((o, zv), pv) in o_whole.iter_mut().zip(z_whole).zip(p_whole) {
                let ln = wide::f32x8::new(*pv).max(wide::f32x8::splat(floor)).ln();
                *o = (wide::f32x8::new(*zv) - ln).to_array();
            }
            for ((o, &zv), &pv) in o_tail.iter_mut().zip(z_tail).zip(p_tail) {
                *o = zv - pv.max(floor).ln();
            }
        }
        _ => {
            for ((o, &z), &p) in out.iter_mut().zip(logits).zip(q) {
                *o = T::from_f64(z.to_f64() - p.to_f64().max(floor as f64).ln());
            }
        }
    }
    out
}

/// Fine pixels per band of [`corrected_marginals`]: a band's values for all classes (23 × 2048 f32, 188 kB) stay in
/// the L2 cache between the interpolation and the softmax.
const BAND_PIXELS: usize = 2048;

/// `softmax(logits − P↑)` over the classes, planar: the coarse planar energies `pairwise` interpolated bilinearly at
/// every fine pixel (cell centres at `(k + ½) factor − ½`, held past the outer ones) and subtracted from the fine
/// planar logits. In bands of whole rows, in parallel, each band normalised while its values are in cache (one pass
/// over the output instead of one to correct and one to normalise).
fn corrected_marginals<T: Real>(logits: &[T], pairwise: &[T], fine: Grid, coarse: Grid, factor: usize) -> Vec<T> {
    use rayon::prelude::*;
    let (n, m) = (fine.width * fine.height, coarse.width * coarse.height);
    let taps = |pixel: usize, cells: usize| {
        let u = ((pixel as f64 + 0.5) / factor as f64 - 0.5).clamp(0.0, (cells - 1) as f64);
        let k = (u.floor() as usize).min(cells - 1);
        (k, (k + 1).min(cells - 1), T::from_f64(u - k as f64))
    };
    let columns: Vec<(usize, usize, T)> = (0..fine.width).map(|x| taps(x, coarse.width)).collect();
    let band_rows = (BAND_PIXELS / fine.width).max(1);
    let band = band_rows * fine.width;
    let mut out = vec![T::ZERO; logits.len()];
    matfusion_crf::plane_pieces(&mut out, logits.len() / n, band).into_par_iter().enumerate().for_each(
        |(b, mut planes)| {
            let mut top = vec![T::ZERO; coarse.width];
            for (c, piece) in planes.iter_mut().enumerate() {
                let (plane, energies) = (&logits[c * n..(c + 1) * n], &pairwise[c * m..(c + 1) * m]);
                for (row, y) in piece.chunks_exact_mut(fine.width).zip(b * band_rows..) {
                    let (r0, r1, ty) = taps(y, coarse.height);
                    let (above, below) = (&energies[r0 * coarse.width..], &energies[r1 * coarse.width..]);
                    // The row's vertical interpolation once per cell, then along the row.
                    for ((t, &a), &b) in top.iter_mut().zip(above).zip(below) {
                        *t = a + ty * (b - a);
                    }
                    for ((r, &z), &(c0, c1, tx)) in row.iter_mut().zip(&plane[y * fine.width..]).zip(&columns) {
                        *r = z - (top[c0] + tx * (top[c1] - top[c0]));
                    }
                }
            }
            softmax_across(&mut planes);
        },
    );
    out
}

/// Softmax over the classes of equally long planar pieces, in place.
fn softmax_across<T: Real>(planes: &mut [&mut [T]]) {
    let as_f32: Option<Vec<&mut [f32]>> = planes.iter_mut().map(|p| T::as_f32_mut(p)).collect();
    if let Some(mut planes) = as_f32 {
        matfusion_crf::softmax_across_planes(&mut planes);
        return;
    }
    let mut row = vec![T::ZERO; planes.len()];
    for k in 0..planes.first().map_or(0, |p| p.len()) {
        row.iter_mut().zip(planes.iter()).for_each(|(v, p)| *v = p[k]);
        T::softmax(&mut row);
        row.iter().zip(planes.iter_mut()).for_each(|(&v, p)| p[k] = v);
    }
}

/// The CRF of batch item `b` (its image's kernels, the layer's matrices) and its pixel-major energies `−logits`,
/// after checking the sizes.
fn batch_crf<T: Real>(
    logits: &[T],
    weights: &[T],
    compatibility: &[T],
    image: &[T],
    shape: BatchShape,
    config: &CrfRnnConfig,
    b: usize,
) -> Result<(DenseCrf, Vec<T>), SegmentError> {
    let (l, n) = (shape.classes, shape.pixels());
    let check = |what: &str, got: usize, want: usize| {
        if got == want {
            Ok(())
        } else {
            Err(SegmentError::Shape(format!("CRF-RNN {what} has {got} values, expected {want}")))
        }
    };
    check("logits", logits.len(), shape.batch * l * n)?;
    check("kernel weights", weights.len(), 2 * l * l)?;
    check("compatibility", compatibility.len(), l * l)?;
    check("image", image.len(), shape.batch * 3 * n)?;
    let to_f64 = |v: &[T]| v.iter().map(|x| x.to_f64()).collect::<Vec<f64>>();
    let weight = |k: usize| ClassMatrix::new(l, to_f64(&weights[k * l * l..(k + 1) * l * l]));
    let [smooth, appearance] = config.crf.kernels(&rgb_bytes(image, &shape, b), shape.width, shape.height, None)?;
    let terms = vec![
        PairwiseTerm { kernel: smooth, weight: weight(0)? },
        PairwiseTerm { kernel: appearance, weight: weight(1)? },
    ];
    let crf = DenseCrf::new(l, terms, ClassMatrix::new(l, to_f64(compatibility))?)?
        .with_marginal_storage(config.crf.marginal_storage);
    let unary = planar_to_interleaved(&logits[b * l * n..(b + 1) * l * n], l).into_iter().map(|v| -v).collect();
    Ok((crf, unary))
}

/// The backward pass for `grad_q` (∂L/∂Q, [B, L, H, W]).
pub fn backward_host<T: Real>(forward: &HostForward<T>, grad_q: &[T]) -> HostGradients<T> {
    let shape = forward.shape;
    let (l, n) = (shape.classes, shape.pixels());
    let mut logits = Vec::with_capacity(grad_q.len());
    let mut weights = vec![0.0f64; 2 * l * l];
    let mut compatibility = vec![0.0f64; l * l];
    for (b, (crf, trace)) in forward.crfs.iter().zip(&forward.traces).enumerate() {
        let g = planar_to_interleaved(&grad_q[b * l * n..(b + 1) * l * n], l);
        // The trace and shape are this forward pass's own: their sizes agree by construction.
        let grads = crf.backward(trace, &g).expect("a forward pass's trace matches its gradient");
        // U = −logits.
        logits.extend(interleaved_to_planar(&grads.unary, l).into_iter().map(|v| -v));
        for (k, gw) in grads.weights.iter().enumerate() {
            for (a, &v) in weights[k * l * l..(k + 1) * l * l].iter_mut().zip(gw) {
                *a += v;
            }
        }
        for (a, &v) in compatibility.iter_mut().zip(&grads.compatibility) {
            *a += v;
        }
    }
    let back = |v: Vec<f64>| v.into_iter().map(T::from_f64).collect();
    HostGradients { logits, weights: back(weights), compatibility: back(compatibility) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_average_what_they_cover_and_energies_interpolate_between_cell_centres() {
        // A 5×3 ramp v = x + 10 y in cells of 2×2: the last column and row of cells are partial.
        let (fine, coarse) = (Grid { width: 5, height: 3 }, Grid { width: 3, height: 2 });
        let ramp: Vec<f64> = (0..15).map(|i| (i % 5) as f64 + 10.0 * (i / 5) as f64).collect();
        assert_eq!(cell_means(&ramp, fine, coarse, 2), vec![5.5, 7.5, 9.0, 20.5, 22.5, 24.0]);
        // Two classes, P = 0 for the first and the cell's column index for the second: ln(q₁ / q₀) = −P↑, which
        // between cell centres is linear in x and past the outer centres is held.
        let pairwise: Vec<f64> = (0..12).map(|k| if k < 6 { 0.0 } else { (k % 3) as f64 }).collect();
        let q = corrected_marginals(&[0.0f64; 30], &pairwise, fine, coarse, 2);
        let log_ratio: Vec<f64> = (0..15).map(|i| (q[15 + i] / q[i]).ln()).collect();
        for (got, want) in log_ratio[..5].iter().zip([0.0, -0.25, -0.75, -1.25, -1.75]) {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
        assert_eq!(&log_ratio[10..], &log_ratio[..5]);
        assert!(q[..15].iter().zip(&q[15..]).all(|(a, b)| (a + b - 1.0).abs() < 1e-12));
    }

    #[test]
    fn every_band_of_rows_interpolates_its_own_rows() {
        // 70×61 pixels in cells of 3 (24×21, partial at the edges): several bands of rows. Energies linear in the
        // cell's column and row interpolate to the same linear function of the pixel's position in cell units,
        // held at the outer centres; ln(q₁ / q₀) = −P↑ there, at every pixel, in f32.
        let (fine, coarse, factor) = (Grid { width: 70, height: 61 }, Grid { width: 24, height: 21 }, 3);
        assert!(fine.width * fine.height > 2 * BAND_PIXELS);
        let (a, b) = (0.5f32, -0.25f32);
        let m = coarse.width * coarse.height;
        let pairwise: Vec<f32> = (0..2 * m)
            .map(
                |k| if k < m { 0.0 } else { a * ((k - m) % coarse.width) as f32 + b * ((k - m) / coarse.width) as f32 },
            )
            .collect();
        let q = corrected_marginals(&vec![0f32; 2 * fine.width * fine.height], &pairwise, fine, coarse, factor);
        let cell =
            |pixel: usize, cells: usize| ((pixel as f32 + 0.5) / factor as f32 - 0.5).clamp(0.0, (cells - 1) as f32);
        for y in 0..fine.height {
            for x in 0..fine.width {
                let i = y * fine.width + x;
                let want = -(a * cell(x, coarse.width) + b * cell(y, coarse.height));
                let got = (q[fine.width * fine.height + i] / q[i]).ln();
                assert!((got - want).abs() < 1e-4, "pixel ({x}, {y}): {got} vs {want}");
            }
        }
    }
}
