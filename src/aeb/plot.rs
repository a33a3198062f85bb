//! The TP/FP operating-curve PNG of `blind aeb eval --curve`.
//!
//! Text (axis labels, legend) needs a TrueType font, found as for every figure of the crate
//! ([`crate::plot::text_available`]: `BLIND_PLOT_FONT`, else the usual system paths); the
//! chart is drawn without text when there is none.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{Context, Result, anyhow};
use plotters::prelude::*;

use crate::plot::{FAMILY, text_available};

/// One method at one k: (FP rate %, TP score %) per policy.
#[derive(Clone, Debug)]
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Curves of one group (a method at one k) share a colour ...
    pub group: usize,
    /// ... and are told apart by a dashed line (e.g. the int8 build).
    pub dashed: bool,
}

/// The tab10 palette: one colour per group, 10 before they repeat.
const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Writes the operating curves (x: FP rate %, y: TP score %) to `path`.
pub fn operating_curve(path: &Path, curves: &[Curve]) -> Result<()> {
    let size = (900u32, 640u32);
    let mut buf = vec![255u8; (size.0 * size.1 * 3) as usize];
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        let x_max = curves
            .iter()
            .flat_map(|c| c.points.iter().map(|p| p.0))
            .fold(1.0f64, f64::max)
            * 1.05;
        let text = text_available();
        let mut builder = ChartBuilder::on(&root);
        builder.margin(16);
        if text {
            builder
                .caption("AEB operating curve", (FAMILY, 20))
                .x_label_area_size(45)
                .y_label_area_size(55);
        }
        let mut chart = builder
            .build_cartesian_2d(0.0..x_max, 0.0..100.0)
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc("FP rate (%)")
                .y_desc("TP score (%)")
                .label_style((FAMILY, 14));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| err(&e))?;
        for c in curves {
            let color = COLORS[c.group % COLORS.len()];
            let mut pts = c.points.clone();
            pts.retain(|p| p.0.is_finite() && p.1.is_finite());
            pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
            let style = color.stroke_width(2);
            let series = if c.dashed {
                chart.draw_series(DashedLineSeries::new(pts.iter().copied(), 6, 4, style))
            } else {
                chart.draw_series(LineSeries::new(pts.iter().copied(), style))
            }
            .map_err(|e| err(&e))?;
            if text {
                let dashed = c.dashed;
                series.label(c.label.clone()).legend(move |(x, y)| {
                    let end = if dashed { x + 8 } else { x + 18 };
                    PathElement::new(vec![(x, y), (end, y)], color.stroke_width(2))
                });
            }
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                .map_err(|e| err(&e))?;
        }
        if text {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .label_font((FAMILY, 13))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), size.0, size.1);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc
        .write_header()
        .with_context(|| format!("writing {}", path.display()))?;
    w.write_image_data(&buf)
        .with_context(|| format!("writing {}", path.display()))?;
    w.finish()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
