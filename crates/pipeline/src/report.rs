//! `report.html`: one self-contained page (no scripts, no external resources: images are inline PNG data, plots
//! inline SVG) with the trajectory's top view (against the aligned ground truth when there is one), sample keyframes
//! with their material overlays, the area per material, stage timings, and — when the dataset has labels — the
//! keyframes' segmentation scores and confusion matrix.

use std::fmt::Write as _;
use std::path::Path;

use matfusion_core::alignment::umeyama;
use matfusion_core::material::{label_overlay, Material, NUM_MATERIALS};
use matfusion_core::{Error, Image, Pose, Result, Trajectory};
use matfusion_eval::segmentation::ConfusionMatrix;
use matfusion_io::atomic::write_atomic;
use nalgebra::Point3;

use crate::run::RunSummary;

/// A keyframe shown in the report.
pub struct KeyframeSample {
    /// Frame index.
    pub index: usize,
    /// Colour image.
    pub colour: Image<u8>,
    /// Predicted labels, when segmented.
    pub prediction: Option<Image<u8>>,
}

/// Everything the report shows.
pub struct ReportInput<'a> {
    /// Heading (the dataset's name).
    pub title: String,
    /// The run's figures.
    pub summary: &'a RunSummary,
    /// Estimated `(frame, timestamp, world_from_camera)`.
    pub trajectory: &'a [(usize, f64, Pose)],
    /// The dataset's ground truth.
    pub ground_truth: Option<&'a Trajectory>,
    /// A few keyframes.
    pub samples: Vec<KeyframeSample>,
    /// Mesh area per material (index 23 = unknown), m².
    pub areas_m2: [f64; NUM_MATERIALS + 1],
    /// Keyframe predictions against the dataset's labels.
    pub confusion: Option<ConfusionMatrix>,
}

/// Colour of the estimated trajectory in the plot (the report test looks for it in a screenshot).
pub const TRAJECTORY_COLOUR: &str = "#d62728";
const GROUND_TRUTH_COLOUR: &str = "#1f77b4";

fn png_base64(image: &Image<u8>) -> Result<String> {
    let colour = match image.channels() {
        1 => image::ExtendedColorType::L8,
        3 => image::ExtendedColorType::Rgb8,
        c => return Err(Error::Invalid(format!("report image with {c} channels"))),
    };
    let mut bytes = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut bytes),
        image.data(),
        image.width(),
        image.height(),
        colour,
    )
    .map_err(|e| Error::Invalid(format!("report image: {e}")))?;
    Ok(base64(&bytes))
}

/// Standard base64 (RFC 4648) with padding.
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [chunk[0], *chunk.get(1).unwrap_or(&0), *chunk.get(2).unwrap_or(&0)];
        let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(ALPHABET[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Nearest-neighbour resampling of a label image to `width` × `height` (predictions may be at the network's
/// resolution, below the camera's).
fn labels_at_size(labels: &Image<u8>, width: u32, height: u32) -> Image<u8> {
    if (labels.width(), labels.height()) == (width, height) {
        return labels.clone();
    }
    let mut out = Image::filled(width, height, 1, 0u8);
    for y in 0..height {
        let sy = ((y as u64 * labels.height() as u64) / height as u64) as u32;
        for x in 0..width {
            let sx = ((x as u64 * labels.width() as u64) / width as u64) as u32;
            out.pixel_mut(x, y)[0] = labels.pixel(sx, sy)[0];
        }
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// The top view: positions projected on the plane of the two axes along which the estimate spreads most; the ground
/// truth is aligned to the estimate (Umeyama over timestamp-matched positions) before plotting.
fn trajectory_svg(input: &ReportInput) -> String {
    let estimate: Vec<Point3<f64>> =
        input.trajectory.iter().map(|(_, _, p)| Point3::from(p.translation.vector)).collect();
    let mut truth: Vec<Point3<f64>> = Vec::new();
    if let Some(gt) = input.ground_truth {
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for (i, &(_, t, _)) in input.trajectory.iter().enumerate() {
            if let Some(g) = gt.pose_at(t, 0.02) {
                src.push(Point3::from(g.translation.vector));
                dst.push(estimate[i]);
            }
        }
        if let Some(a) = umeyama(&src, &dst, false) {
            truth = gt.poses().iter().map(|p| a.apply(&Point3::from(p.world_from_camera.translation.vector))).collect();
        }
    }
    if estimate.is_empty() {
        return "<p>No tracked frame.</p>".into();
    }
    let extent = |axis: usize| {
        let (lo, hi) = estimate.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p[axis]), hi.max(p[axis])));
        hi - lo
    };
    let mut axes = [0usize, 1, 2];
    axes.sort_by(|&a, &b| extent(b).total_cmp(&extent(a)));
    let (u, v) = (axes[0], axes[1]);
    let all: Vec<&Point3<f64>> = estimate.iter().chain(&truth).collect();
    let (umin, umax) = all.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p[u]), hi.max(p[u])));
    let (vmin, vmax) = all.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| (lo.min(p[v]), hi.max(p[v])));
    let span = (umax - umin).max(vmax - vmin).max(1e-3);
    let (size, margin) = (480.0, 20.0);
    let map = |p: &Point3<f64>| {
        let x = margin + (p[u] - umin) / span * (size - 2.0 * margin);
        let y = size - margin - (p[v] - vmin) / span * (size - 2.0 * margin);
        format!("{x:.1},{y:.1}")
    };
    let line = |points: &[Point3<f64>], colour: &str, width: f64| {
        let pts: Vec<String> = points.iter().map(map).collect();
        format!(r#"<polyline fill="none" stroke="{colour}" stroke-width="{width}" points="{}"/>"#, pts.join(" "))
    };
    let names = ["x", "y", "z"];
    let mut svg = format!(
        r##"<svg width="{size}" height="{size}" viewBox="0 0 {size} {size}" role="img" aria-label="trajectory top view"><rect width="100%" height="100%" fill="white" stroke="#ccc"/>"##
    );
    if !truth.is_empty() {
        svg.push_str(&line(&truth, GROUND_TRUTH_COLOUR, 2.0));
    }
    svg.push_str(&line(&estimate, TRAJECTORY_COLOUR, 3.0));
    let _ = write!(
        svg,
        r#"<text x="{margin}" y="14" font-size="12">{} (horizontal) / {} (vertical), {:.2} m across</text></svg>"#,
        names[u], names[v], span
    );
    svg
}

fn areas_svg(areas: &[f64; NUM_MATERIALS + 1]) -> String {
    let mut rows: Vec<(String, [u8; 3], f64)> = Material::ALL
        .iter()
        .map(|m| (m.display_name().to_string(), m.colour(), areas[m.label() as usize]))
        .filter(|r| r.2 > 0.0)
        .collect();
    if areas[NUM_MATERIALS] > 0.0 {
        rows.push(("unlabelled".into(), [200, 200, 200], areas[NUM_MATERIALS]));
    }
    rows.sort_by(|a, b| b.2.total_cmp(&a.2));
    if rows.is_empty() {
        return "<p>No surface.</p>".into();
    }
    let max = rows[0].2.max(1e-9);
    let height = 22 * rows.len() + 10;
    let mut svg = format!(r#"<svg width="560" height="{height}" role="img" aria-label="area per material">"#);
    for (i, (name, c, a)) in rows.iter().enumerate() {
        let y = 5 + 22 * i;
        let w = 360.0 * a / max;
        let _ = write!(
            svg,
            r#"<text x="120" y="{}" font-size="13" text-anchor="end">{}</text><rect x="128" y="{y}" width="{w:.1}" height="16" fill="rgb({},{},{})"/><text x="{:.1}" y="{}" font-size="12">{a:.2} m²</text>"#,
            y + 13,
            escape(name),
            c[0],
            c[1],
            c[2],
            134.0 + w,
            y + 13
        );
    }
    svg.push_str("</svg>");
    svg
}

/// Writes the report to `path` (atomically).
pub fn write_report(path: &Path, input: &ReportInput) -> Result<()> {
    let s = input.summary;
    let mut html = String::new();
    let _ = write!(
        html,
        r#"<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>matfusion — {title}</title><style>
body{{font-family:sans-serif;margin:2em;max-width:1100px;color:#222}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} th{{background:#f3f3f3}} img{{max-width:100%}}
.kf{{display:inline-block;margin:4px;width:340px;vertical-align:top;font-size:12px}} .row{{display:flex;gap:2em;flex-wrap:wrap}}
</style></head><body><h1>matfusion — {title}</h1>"#,
        title = escape(&input.title)
    );
    let ate = s.ate_rmse_m.map_or("–".to_string(), |a| format!("{:.2} cm", a * 100.0));
    let _ = write!(
        html,
        "<p>{} frames ({} tracked, {} dropped, {} unreadable, {} lost), {} keyframes ({} labelled by {}), {} loop \
         closures. Wall time {:.1} s for {:.1} s of recording: real-time factor {:.2} ({:?}). ATE RMSE {ate}. Peak \
         memory {:.0} MB.{}</p>",
        s.frames,
        s.frames_tracked,
        s.dropped_frames,
        s.unreadable_frames.len(),
        s.lost_frames,
        s.keyframes,
        s.keyframes_labelled,
        escape(&s.segmenter),
        s.loop_closures,
        s.wall_s,
        s.sequence_s,
        s.realtime_factor,
        s.schedule,
        s.peak_memory_mb,
        if s.interrupted { " <b>Interrupted</b>: the outputs hold what was built until then." } else { "" }
    );
    let legend = if input.ground_truth.is_some() {
        format!(
            r#"<span style="color:{TRAJECTORY_COLOUR}">■ estimate</span> <span style="color:{GROUND_TRUTH_COLOUR}">■ ground truth (aligned)</span>"#
        )
    } else {
        format!(r#"<span style="color:{TRAJECTORY_COLOUR}">■ estimate</span> (no ground truth)"#)
    };
    let _ = write!(
        html,
        r#"<div class="row"><div><h2>Trajectory (top view)</h2>{}<p>{legend}</p></div><div><h2>Area per material</h2>{}</div></div>"#,
        trajectory_svg(input),
        areas_svg(&input.areas_m2)
    );
    let st = &s.stages;
    let _ = write!(
        html,
        "<h2>Stage timings</h2><table><tr><th>stage</th><th>ms</th></tr><tr><td>read (mean per frame)</td><td>{:.1}</td></tr>\
         <tr><td>tracking (median per frame)</td><td>{:.1}</td></tr><tr><td>tracking (mean per frame)</td><td>{:.1}</td></tr>\
         <tr><td>segmentation (mean per keyframe)</td><td>{:.1}</td></tr><tr><td>mapping (mean per keyframe)</td><td>{:.1}</td></tr>\
         <tr><td>re-integration after loop closures (total)</td><td>{:.1}</td></tr></table>\
         <p>Threads: tracking {}, segmentation {}, mapping {}.</p>\
         <p>Each stage's last work ended at (s from the start): tracking {:.2}, final optimisation {:.2}, segmentation {:.2}, mapping {:.2} (the recording spans {:.2} s).</p>",
        st.read_ms_mean, st.tracking_ms_median, st.tracking_ms_mean, st.segmentation_ms_mean, st.mapping_ms_mean, st.reintegration_ms_total,
        s.threads.tracking, s.threads.segmentation, s.threads.mapping,
        s.ends.tracking_s, s.ends.optimisation_s, s.ends.segmentation_s, s.ends.mapping_s, s.sequence_s
    );
    if let Some(confusion) = &input.confusion {
        let sc = confusion.scores();
        let _ = write!(
            html,
            "<h2>Keyframe segmentation against the dataset's labels</h2><table><tr><th>pixel accuracy</th><th>mean accuracy</th>\
             <th>mean IoU</th><th>f.w. IoU</th><th>pixels</th></tr><tr><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td></tr></table>\
             <p>Confusion matrix (rows: truth, columns: prediction, 23 MINC classes in order):</p><img alt=\"confusion matrix\" src=\"data:image/png;base64,{}\">",
            sc.pixel_accuracy, sc.mean_accuracy, sc.mean_iou, sc.frequency_weighted_iou, sc.pixels, png_base64(&confusion.to_image(12))?
        );
    }
    if !input.samples.is_empty() {
        html.push_str("<h2>Keyframes</h2>");
        for k in &input.samples {
            let shown = match &k.prediction {
                Some(labels) => {
                    label_overlay(&k.colour, &labels_at_size(labels, k.colour.width(), k.colour.height()), 0.55)
                }
                None => k.colour.clone(),
            };
            let _ = write!(
                html,
                r#"<div class="kf"><img alt="keyframe {i}" src="data:image/png;base64,{}"><br>frame {i}{}</div>"#,
                png_base64(&shown)?,
                if k.prediction.is_some() { " with its material overlay" } else { " (not segmented)" },
                i = k.index
            );
        }
        html.push_str("<p>Material colours:</p><p>");
        for m in Material::ALL {
            let c = m.colour();
            let _ = write!(
                html,
                r#"<span style="background:rgb({},{},{});padding:0 6px">&nbsp;</span> {} "#,
                c[0],
                c[1],
                c[2],
                m.display_name()
            );
        }
        html.push_str("</p>");
    }
    html.push_str("</body></html>\n");
    write_atomic(path, |w| std::io::Write::write_all(w, html.as_bytes()))
}

/// How many keyframes the report shows.
pub const REPORT_KEYFRAMES: usize = 6;

/// Builds the report of a finished run from its result and its dataset (ground truth, keyframe colour images and
/// labels re-read from the dataset) and writes it to `path`. Keyframes that can no longer be read are left out of
/// the samples and the scores.
pub fn write_run_report(
    path: &Path,
    result: &crate::run::RunResult,
    areas_m2: [f64; NUM_MATERIALS + 1],
    dataset: &dyn matfusion_io::Dataset,
) -> Result<()> {
    let keyframes = &result.keyframes;
    let step = keyframes.len().div_ceil(REPORT_KEYFRAMES).max(1);
    let mut samples = Vec::new();
    let mut confusion = dataset.has_labels().then(|| ConfusionMatrix::new(NUM_MATERIALS));
    for (k, record) in keyframes.iter().enumerate() {
        let wanted = k % step == 0 && samples.len() < REPORT_KEYFRAMES;
        if !wanted && (confusion.is_none() || record.prediction.is_none()) {
            continue;
        }
        let Ok(frame) = dataset.frame(record.index) else { continue };
        if let (Some(c), Some(truth), Some(prediction)) = (confusion.as_mut(), &frame.labels, &record.prediction) {
            c.add_images(&labels_at_size(prediction, truth.width(), truth.height()), truth)?;
        }
        if wanted {
            samples.push(KeyframeSample {
                index: record.index,
                colour: frame.colour,
                prediction: record.prediction.clone(),
            });
        }
    }
    let title = dataset.header().root.file_name().map_or("run".to_string(), |n| n.to_string_lossy().into_owned());
    let input = ReportInput {
        title,
        summary: &result.summary,
        trajectory: &result.trajectory,
        ground_truth: dataset.ground_truth(),
        samples,
        areas_m2,
        confusion: confusion.filter(|c| c.scores().pixels > 0),
    };
    write_report(path, &input)
}

#[cfg(test)]
mod tests {
    use super::base64;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (input, expected) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(input.as_bytes()), expected);
        }
    }
}
