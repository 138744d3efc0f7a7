//! Figures like the paper's Figs. 6-14: heading and offset against distance (ground truth and
//! the estimate the controllers saw), or speed and gap for car following. Drawn by plotters into
//! an RGB buffer and written as PNG; text uses the DejaVu Sans font shipped in assets/ (Bitstream
//! Vera licence, see assets/DejaVuSans-LICENSE.txt), so figures look the same on every machine.

use crate::runs::{fmt_num, Run};
use crate::{Error, FrameRow, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

fn register_font() {
    REGISTER.call_once(|| {
        // The shipped file is a valid TrueType font; a failure here is a packaging bug.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

pub const WIDTH: u32 = 1100;
pub const HEIGHT: u32 = 760;

/// A named line: label, colour, (distance, value) points.
type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);

struct Panel<'a> {
    y_desc: &'a str,
    series: Vec<Series<'a>>,
}

fn range(panel: &Panel) -> (f64, f64) {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for (_, _, pts) in &panel.series {
        for &(_, y) in pts {
            if y.is_finite() {
                lo = lo.min(y);
                hi = hi.max(y);
            }
        }
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-3);
    (lo - pad, hi + pad)
}

fn series(rows: &[FrameRow], f: impl Fn(&FrameRow) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter().filter_map(|r| f(r).map(|y| (r.s_m, y))).collect()
}

/// The figure of one run, written to `path` (PNG, atomically).
pub fn run_figure(run: &Run, path: &Path) -> Result<()> {
    register_font();
    let rows = &run.file.rows;
    let title = format!(
        "{} on {} at {} km/h ({} latency, {} perception)",
        run.controller(),
        run.track(),
        fmt_num(run.speed_kmh()),
        run.latency(),
        run.perception()
    );
    const EST: RGBColor = RGBColor(214, 39, 40);
    const TRUE: RGBColor = RGBColor(20, 20, 20);
    const LEAD: RGBColor = RGBColor(31, 119, 180);
    let panels = if run.scenario() == "car-following" {
        vec![
            Panel {
                y_desc: "speed v (m/s)",
                series: vec![
                    ("ego", TRUE, series(rows, |r| Some(r.speed_mps))),
                    ("lead", LEAD, series(rows, |r| r.lead_speed_mps)),
                ],
            },
            Panel {
                y_desc: "gap D (m)",
                series: vec![
                    ("gap", TRUE, series(rows, |r| r.lead_gap_m)),
                    ("radar", EST, series(rows, |r| r.radar_gap_m)),
                    (
                        "D_r",
                        LEAD,
                        series(rows, |r| r.lead_gap_m.map(|_| crate::report::REF_GAP_M)),
                    ),
                ],
            },
        ]
    } else {
        vec![
            Panel {
                y_desc: "heading θ (rad)",
                series: vec![
                    // The estimate first, so the truth stays visible on top of its noise.
                    ("estimate", EST, series(rows, |r| Some(r.est_heading_rad))),
                    ("ground truth", TRUE, series(rows, |r| r.true_heading_rad)),
                ],
            },
            Panel {
                y_desc: "offset Δ (m)",
                series: vec![
                    // The estimate first, so the truth stays visible on top of its noise.
                    ("estimate", EST, series(rows, |r| Some(r.est_offset_m))),
                    ("ground truth", TRUE, series(rows, |r| r.true_offset_m)),
                ],
            },
        ]
    };
    let (x0, x1) = match (rows.first(), rows.last()) {
        (Some(a), Some(b)) if b.s_m > a.s_m => (a.s_m, b.s_m),
        (Some(a), _) => (a.s_m, a.s_m + 1.0),
        _ => (0.0, 1.0),
    };
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    let perr = |e: String| Error::Plot {
        path: path.to_path_buf(),
        message: e,
    };
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| perr(e.to_string()))?;
        let root = root
            .titled(&title, ("sans-serif", 22))
            .map_err(|e| perr(e.to_string()))?;
        let areas = root.split_evenly((panels.len(), 1));
        for (area, panel) in areas.iter().zip(&panels) {
            let (y0, y1) = range(panel);
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| perr(e.to_string()))?;
            chart
                .configure_mesh()
                .x_desc("distance (m)")
                .y_desc(panel.y_desc)
                .label_style(("sans-serif", 14))
                .axis_desc_style(("sans-serif", 16))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(|e| perr(e.to_string()))?;
            for (name, color, pts) in &panel.series {
                if pts.is_empty() {
                    continue;
                }
                let c = *color;
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(1)))
                    .map_err(|e| perr(e.to_string()))?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(("sans-serif", 14))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(|e| perr(e.to_string()))?;
        }
        root.present().map_err(|e| perr(e.to_string()))?;
    }
    write_png(path, WIDTH, HEIGHT, buf)
}

fn write_png(path: &Path, w: u32, h: u32, rgb: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, rgb).expect("buffer has w x h x 3 bytes");
    let (atomic, file) = vpd_log::AtomicFile::create(path)?;
    let mut out = std::io::BufWriter::new(file);
    img.write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| Error::Plot {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    let file = out.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
    atomic.commit(file)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::MetricsFile;
    use std::collections::BTreeMap;

    #[test]
    fn draws_a_png() {
        let rows = (0..500)
            .map(|i| FrameRow {
                s_m: i as f64 * 2.0,
                true_heading_rad: Some((i as f64 * 0.02).sin() * 0.01),
                est_heading_rad: (i as f64 * 0.02).sin() * 0.012,
                true_offset_m: Some((i as f64 * 0.01).cos() * 0.2),
                est_offset_m: (i as f64 * 0.01).cos() * 0.25,
                ..Default::default()
            })
            .collect();
        let run = Run {
            file: MetricsFile {
                path: "x".into(),
                rows,
                metadata: BTreeMap::new(),
            },
            config: Some(crate::RunConfig::default()),
            outcome: None,
            partition: BTreeMap::new(),
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("fig.png");
        run_figure(&run, &p).unwrap();
        let img = image::open(&p).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
        // Something other than white was drawn, including red estimate lines.
        assert!(img
            .pixels()
            .any(|p| p.0 == [214, 39, 40] || (p.0[0] > 150 && p.0[1] < 100)));
    }
}
