//! PNG figures: a small reusable chart core ([`write_png`], [`titled`], [`axes`]) and the
//! example-prediction figure of `blind eval --plot` ([`prediction_png`]).
//!
//! Drawing is `plotters` on its RGB bitmap backend; the `png` crate encodes the buffer.
//!
//! # Text
//!
//! `plotters` renders text with `ab_glyph` from a TrueType font registered at run time: the
//! file named by the environment variable `BLIND_PLOT_FONT`, else the first that exists of
//! [`FONT_PATHS`] (DejaVu Sans, Liberation Sans, Arial on Linux, macOS and Windows). Without
//! one (or with `BLIND_PLOT_FONT` set to an empty string), figures are drawn without titles,
//! tick labels or legends, never failing for want of a font. [`text_available`] says which.
//!
//! # Reuse
//!
//! ```no_run
//! use blind::plot::{Axes, axes, titled, write_png};
//! use plotters::prelude::*;
//! write_png("curve.png".as_ref(), (800, 600), |root| {
//!     let area = titled(root, "operating curve")?;
//!     let spec = Axes { x_label: "FP rate", y_label: "TP score", x: 0.0..1.0, y: 0.0..1.0 };
//!     let mut chart = axes(&area, &spec)?;
//!     chart
//!         .draw_series(LineSeries::new([(0.0, 0.0), (0.5, 0.9), (1.0, 1.0)], &BLUE))
//!         .map_err(blind::plot::draw_error)?;
//!     Ok(())
//! })
//! .unwrap();
//! ```

use std::fs::File;
use std::io::BufWriter;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::kinematics::Pose;
use crate::predictor::sanitize;
use crate::types::{Distribution, HISTORY_DT_S, HISTORY_LEN, History, Indicator, Trajectory};

/// Fonts tried in order when `BLIND_PLOT_FONT` is not set.
pub const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Font family every text style here uses (registered under this name).
/// The font family [`text_available`] registers; draw text in it.
pub const FAMILY: &str = "sans-serif";

/// Why a figure could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Encode { path: PathBuf, message: String },
    /// A drawing call failed (the path is added by [`write_png`]).
    #[error("{0}")]
    Draw(String),
    #[error("{}: drawing: {message}", path.display())]
    DrawFile { path: PathBuf, message: String },
}

/// Turns a `plotters` error into a [`PlotError::Draw`].
pub fn draw_error<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Registers a font once per process; true when text can be drawn.
pub fn text_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        let candidates: Vec<PathBuf> = match std::env::var_os("BLIND_PLOT_FONT") {
            Some(p) if p.is_empty() => return false,
            Some(p) => vec![PathBuf::from(p)],
            None => FONT_PATHS.iter().map(PathBuf::from).collect(),
        };
        for p in candidates {
            if let Ok(bytes) = std::fs::read(&p) {
                // plotters keeps fonts for the life of the process: leaking is the API.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(FAMILY, FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// The drawing area of a figure.
pub type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// A 2-D chart in f64 data coordinates.
pub type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draws a `size` (width, height in pixels) figure on a white background with `draw` and
/// writes it to `path` as an RGB PNG.
pub fn write_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> Result<(), PlotError>,
) -> Result<(), PlotError> {
    let with_path = |e: PlotError| match e {
        PlotError::Draw(message) => PlotError::DrawFile {
            path: path.to_path_buf(),
            message,
        },
        e => e,
    };
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        draw(&root).map_err(with_path)?;
        root.present().map_err(|e| with_path(draw_error(e)))?;
    }
    let file = File::create(path).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut enc = png::Encoder::new(BufWriter::new(file), size.0, size.1);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let encode_err = |e: png::EncodingError| PlotError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut w = enc.write_header().map_err(encode_err)?;
    w.write_image_data(&buf).map_err(encode_err)?;
    w.finish().map_err(encode_err)
}

/// `area` with `title` drawn on top (when text is available); the rest of the area.
pub fn titled<'a>(area: &Area<'a>, title: &str) -> Result<Area<'a>, PlotError> {
    if text_available() && !title.is_empty() {
        area.titled(title, (FAMILY, 22)).map_err(draw_error)
    } else {
        Ok(area.margin(8, 8, 8, 8))
    }
}

/// Axis labels and data ranges of [`axes`].
#[derive(Clone, Debug)]
pub struct Axes<'s> {
    pub x_label: &'s str,
    pub y_label: &'s str,
    pub x: Range<f64>,
    pub y: Range<f64>,
}

/// Pixels left for axis labels beside a chart (0 without text).
fn label_area() -> (u32, u32) {
    if text_available() { (40, 50) } else { (0, 0) }
}

/// A chart on `area` with a light grid and, when text is available, tick and axis labels.
pub fn axes<'a, 'b>(area: &'a Area<'b>, spec: &Axes<'_>) -> Result<Chart<'a, 'b>, PlotError> {
    let (bottom, left) = label_area();
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(bottom)
        .y_label_area_size(left)
        .build_cartesian_2d(spec.x.clone(), spec.y.clone())
        .map_err(draw_error)?;
    let fmt = |v: &f64| {
        if v.abs() >= 10.0 || v.fract() == 0.0 {
            format!("{v:.0}")
        } else {
            format!("{v:.2}")
        }
    };
    let mut mesh = chart.configure_mesh();
    mesh.max_light_lines(1)
        .x_labels(10)
        .y_labels(10)
        .x_label_formatter(&fmt)
        .y_label_formatter(&fmt)
        .light_line_style(RGBColor(242, 242, 242))
        .bold_line_style(RGBColor(215, 215, 215));
    if text_available() {
        mesh.x_desc(spec.x_label)
            .y_desc(spec.y_label)
            .label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 15));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(draw_error)?;
    if !text_available() {
        // No ticks without text: a frame keeps the plot area visible.
        let (x, y) = (spec.x.clone(), spec.y.clone());
        chart
            .draw_series([Rectangle::new(
                [(x.start, y.start), (x.end, y.end)],
                RGBColor(190, 190, 190).stroke_width(1),
            )])
            .map_err(draw_error)?;
    }
    Ok(chart)
}

/// Widens the shorter of `x`, `y` (about its centre) so one metre is as long on both axes in
/// a plot area of `w × h` pixels.
pub fn equal_aspect(x: Range<f64>, y: Range<f64>, w: u32, h: u32) -> (Range<f64>, Range<f64>) {
    let (w, h) = (f64::from(w.max(1)), f64::from(h.max(1)));
    let (xs, ys) = ((x.end - x.start) / w, (y.end - y.start) / h);
    let widen = |r: Range<f64>, span: f64| {
        let c = 0.5 * (r.start + r.end);
        c - 0.5 * span..c + 0.5 * span
    };
    if xs > ys {
        (x, widen(y, xs * h))
    } else {
        (widen(x, ys * w), y)
    }
}

/// Ego-frame positions of the history samples (oldest first, the last one at the origin),
/// driven backwards from "now" along the sanitized speeds and curvatures: the segment into
/// sample i uses the mean of samples i−1 and i.
pub fn history_path(h: &History) -> [[f32; 2]; HISTORY_LEN] {
    let (h, _) = sanitize(h);
    let mut out = [[0.0; 2]; HISTORY_LEN];
    let mut pose = Pose::default();
    for i in (1..HISTORY_LEN).rev() {
        let v = 0.5 * f64::from(h.speed[i] + h.speed[i - 1]);
        let k = 0.5 * f64::from(h.curvature[i] + h.curvature[i - 1]);
        pose = pose.advance(-v * f64::from(HISTORY_DT_S), k);
        out[i - 1] = [pose.x as f32, pose.y as f32];
    }
    out
}

/// The part of segment `a`–`b` inside the rectangle `x` × `y` (Liang–Barsky); `None` when
/// it lies outside or is not finite.
pub fn clip_segment(
    a: (f64, f64),
    b: (f64, f64),
    x: &Range<f64>,
    y: &Range<f64>,
) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - x.start),
        (dx, x.end - a.0),
        (-dy, a.1 - y.start),
        (dy, y.end - a.1),
    ] {
        if !(p.is_finite() && q.is_finite()) {
            return None;
        }
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    (t0 <= t1).then_some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

/// One panel of [`prediction_png`]: a method's candidates.
pub struct Panel<'d> {
    pub title: String,
    pub dist: &'d Distribution,
}

fn indicator_name(i: Indicator) -> &'static str {
    match i {
        Indicator::Off => "off",
        Indicator::Left => "left",
        Indicator::Right => "right",
    }
}

/// A one-line description of a history for figure titles.
pub fn describe(h: &History) -> String {
    let n = HISTORY_LEN - 1;
    format!(
        "{}, v = {:.1} m/s, curvature = {:+.4} 1/m, indicator {}",
        h.vehicle_type.name(),
        h.speed[n],
        h.curvature[n],
        indicator_name(h.indicator[n]),
    )
}

const TRUTH: RGBColor = RGBColor(0, 0, 0);
const HISTORY: RGBColor = RGBColor(120, 120, 120);
const CTRV: RGBColor = RGBColor(214, 39, 40);
const CANDIDATE: RGBColor = RGBColor(31, 119, 180);

/// Writes a figure of one window: per panel the history path behind "now" (grey), the
/// ground truth (black), the panel's candidates (blue, opacity ∝ weight / largest weight,
/// heaviest drawn last) and the CTRV rollout (red, dashed). Ego frame, x forward and y left,
/// equal metres on both axes.
pub fn prediction_png(
    path: &Path,
    title: &str,
    history: &History,
    truth: &Trajectory,
    ctrv: &Trajectory,
    panels: &[Panel<'_>],
) -> Result<(), PlotError> {
    let past = history_path(history);
    // The view: history, truth and CTRV (at least 12 m × 8 m), widened to take in the
    // candidates but by at most half its size (plus 10 m) on each side, so one wild candidate
    // cannot shrink the truth to a dot; what lies beyond is clipped.
    let finite = |p: &&[f32; 2]| p[0].is_finite() && p[1].is_finite();
    let bounds = |pts: &mut dyn Iterator<Item = &[f32; 2]>, init: [f64; 4]| {
        pts.filter(finite).fold(init, |b, p| {
            let (x, y) = (f64::from(p[0]), f64::from(p[1]));
            [b[0].min(x), b[1].max(x), b[2].min(y), b[3].max(y)]
        })
    };
    let base = bounds(
        &mut past.iter().chain(truth).chain(ctrv),
        [-2.0, 10.0, -4.0, 4.0],
    );
    let all = bounds(
        &mut panels
            .iter()
            .flat_map(|p| p.dist.candidates().flat_map(|(t, _)| t.iter())),
        base,
    );
    let mx = 10.0 + 0.5 * (base[1] - base[0]);
    let my = 10.0 + 0.5 * (base[3] - base[2]);
    let (x0, x1) = (all[0].max(base[0] - mx), all[1].min(base[1] + mx));
    let (y0, y1) = (all[2].max(base[2] - my), all[3].min(base[3] + my));
    let pad = 0.04 * (x1 - x0).max(y1 - y0);
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);

    let n = panels.len().max(1) as u32;
    let panel_w = 620;
    let size = (panel_w * n, 560);
    write_png(path, size, |root| {
        let body = titled(root, title)?;
        let (bottom, left) = label_area();
        let (bw, bh) = body.dim_in_pixel();
        let plot_w = (bw / n).saturating_sub(left + 20);
        let plot_h = bh.saturating_sub(bottom + 20 + if text_available() { 26 } else { 0 });
        let (xr, yr) = equal_aspect(x0..x1, y0..y1, plot_w, plot_h);
        for (area, panel) in body.split_evenly((1, n as usize)).iter().zip(panels) {
            let area = titled(area, &panel.title)?;
            let spec = Axes {
                x_label: "x forward (m)",
                y_label: "y left (m)",
                x: xr.clone(),
                y: yr.clone(),
            };
            let mut chart = axes(&area, &spec)?;
            let pts = |t: &[[f32; 2]]| -> Vec<(f64, f64)> {
                t.iter()
                    .map(|p| (f64::from(p[0]), f64::from(p[1])))
                    .collect()
            };
            let wmax = panel
                .dist
                .candidates()
                .map(|(_, w)| w)
                .fold(0.0f32, f32::max)
                .max(1e-9);
            let mut order: Vec<(&Trajectory, f32)> = panel.dist.candidates().collect();
            order.sort_by(|a, b| a.1.total_cmp(&b.1));
            let mut first = true;
            for (t, w) in order.iter().copied() {
                let alpha = 0.12 + 0.88 * f64::from((w / wmax).clamp(0.0, 1.0));
                let style = CANDIDATE.mix(alpha).stroke_width(2);
                let mut line = vec![(0.0, 0.0)];
                line.extend(pts(t));
                let segments = line
                    .windows(2)
                    .filter_map(|w| clip_segment(w[0], w[1], &xr, &yr))
                    .map(|(a, b)| PathElement::new(vec![a, b], style));
                let s = chart.draw_series(segments).map_err(draw_error)?;
                if first {
                    s.label("candidates (opacity: weight)")
                        .legend(move |(x, y)| {
                            PathElement::new([(x, y), (x + 20, y)], CANDIDATE.stroke_width(2))
                        });
                    first = false;
                }
                let inside = pts(t)
                    .into_iter()
                    .filter(|p| xr.contains(&p.0) && yr.contains(&p.1));
                chart
                    .draw_series(inside.map(|p| Circle::new(p, 2, style)))
                    .map_err(draw_error)?;
            }
            let mut ctrv_line = vec![(0.0, 0.0)];
            ctrv_line.extend(pts(ctrv));
            chart
                .draw_series(DashedLineSeries::new(ctrv_line, 8, 5, CTRV.stroke_width(2)))
                .map_err(draw_error)?
                .label("CTRV")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], CTRV.stroke_width(2)));
            chart
                .draw_series(LineSeries::new(pts(&past), HISTORY.stroke_width(3)))
                .map_err(draw_error)?
                .label("history (1.2 s)")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], HISTORY.stroke_width(3)));
            let mut truth_line = vec![(0.0, 0.0)];
            truth_line.extend(pts(truth));
            chart
                .draw_series(LineSeries::new(truth_line, TRUTH.stroke_width(3)))
                .map_err(draw_error)?
                .label("ground truth (2.0 s)")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], TRUTH.stroke_width(3)));
            chart
                .draw_series(
                    truth.iter().map(|p| {
                        Circle::new((f64::from(p[0]), f64::from(p[1])), 3, TRUTH.filled())
                    }),
                )
                .map_err(draw_error)?;
            chart
                .draw_series([Circle::new((0.0, 0.0), 5, HISTORY.filled())])
                .map_err(draw_error)?;
            if text_available() {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperLeft)
                    .background_style(WHITE.mix(0.85))
                    .border_style(RGBColor(200, 200, 200))
                    .label_font((FAMILY, 13))
                    .draw()
                    .map_err(draw_error)?;
            }
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::integrate;
    use crate::types::STEPS;

    #[test]
    fn history_path_ends_at_origin_and_lies_behind() {
        let h = History {
            speed: [10.0; HISTORY_LEN],
            ..Default::default()
        };
        let p = history_path(&h);
        assert_eq!(p[HISTORY_LEN - 1], [0.0, 0.0]);
        assert!(
            (p[0][0] + 11.0).abs() < 1e-4 && p[0][1].abs() < 1e-6,
            "{p:?}"
        );
    }

    #[test]
    fn history_path_continues_a_constant_arc() {
        // Driving the past backwards and the future forwards on one circle.
        let h = History {
            speed: [10.0; HISTORY_LEN],
            curvature: [0.05; HISTORY_LEN],
            ..Default::default()
        };
        let p = history_path(&h);
        for q in &p {
            let r = (q[0].powi(2) + (q[1] - 20.0).powi(2)).sqrt();
            assert!((r - 20.0).abs() < 1e-3, "{q:?}");
        }
        let mut f = [[0.0; 2]; STEPS];
        integrate(&[10.0; STEPS], &[0.05; STEPS], &mut f);
        assert!(
            f[0][1] > 0.0 && p[10][1] > 0.0,
            "left turn: y > 0 on both sides"
        );
    }

    #[test]
    fn clipping_keeps_the_inside_part() {
        let (x, y) = (0.0..10.0, 0.0..10.0);
        assert_eq!(
            clip_segment((-5.0, 5.0), (5.0, 5.0), &x, &y),
            Some(((0.0, 5.0), (5.0, 5.0)))
        );
        assert_eq!(clip_segment((-5.0, -5.0), (-1.0, 20.0), &x, &y), None);
        assert_eq!(clip_segment((1.0, 1.0), (f64::NAN, 2.0), &x, &y), None);
        let inside = ((1.0, 2.0), (3.0, 4.0));
        assert_eq!(clip_segment(inside.0, inside.1, &x, &y), Some(inside));
    }

    #[test]
    fn equal_aspect_widens_the_short_axis() {
        let (x, y) = equal_aspect(0.0..100.0, -1.0..1.0, 500, 250);
        assert_eq!(x, 0.0..100.0);
        assert!((y.end - y.start - 50.0).abs() < 1e-9 && (y.start + 25.0).abs() < 1e-9);
    }
}
