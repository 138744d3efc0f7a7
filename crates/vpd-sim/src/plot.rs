//! A top view of a track with its curvature coloured (`vpd track show --png`).

use crate::track::Track;
use crate::{Error, Result};

/// Colour of a signed curvature relative to `kmax`: grey straight, red left, blue right.
fn colour(k: f64, kmax: f64) -> [u8; 3] {
    let t = (k.abs() / kmax.max(1e-9)).clamp(0.0, 1.0);
    let g = 150.0 * (1.0 - t);
    if k > 0.0 {
        [(150.0 + 105.0 * t) as u8, g as u8, g as u8]
    } else {
        [g as u8, g as u8, (150.0 + 105.0 * t) as u8]
    }
}

/// Renders the track from above into a `size`-pixel square RGB image (PNG bytes).
pub fn track_png(track: &Track, size: u32) -> Result<Vec<u8>> {
    if !(64..=8192).contains(&size) {
        return Err(Error::Config(format!(
            "--size: expected 64..8192 pixels, got {size}"
        )));
    }
    let (x0, y0, x1, y1) = track.bounds(20.0);
    let scale = (size as f64 - 20.0) / (x1 - x0).max(y1 - y0);
    let n = size as usize;
    let mut img = vec![255u8; n * n * 3];
    let kmax = track.max_curvature();
    let half = track.layout.half_width() + 0.5 * track.layout.marking_width;
    let r = (half * scale).max(1.5);
    let to_px = |x: f64, y: f64| (10.0 + (x - x0) * scale, size as f64 - 10.0 - (y - y0) * scale);
    let stamp = |cx: f64, cy: f64, rad: f64, col: [u8; 3], img: &mut Vec<u8>| {
        let (ua, ub) = (
            (cx - rad).floor().max(0.0) as usize,
            ((cx + rad).ceil() as usize).min(n - 1),
        );
        let (va, vb) = (
            (cy - rad).floor().max(0.0) as usize,
            ((cy + rad).ceil() as usize).min(n - 1),
        );
        for v in va..=vb {
            for u in ua..=ub {
                let (du, dv) = (u as f64 - cx, v as f64 - cy);
                if du * du + dv * dv <= rad * rad {
                    img[3 * (v * n + u)..3 * (v * n + u) + 3].copy_from_slice(&col);
                }
            }
        }
    };
    let step = (0.5 / scale).clamp(0.25, 2.0);
    let mut s = 0.0;
    while s <= track.length() {
        let p = track.pose_at(s, 0.0);
        let (u, v) = to_px(p.x, p.y);
        stamp(u, v, r, colour(track.curvature(s), kmax), &mut img);
        s += step;
    }
    // Start: a black dot; direction: a smaller dot 30 m on.
    let p = track.pose_at(0.0, 0.0);
    let (u, v) = to_px(p.x, p.y);
    stamp(u, v, r + 4.0, [0, 0, 0], &mut img);
    let p = track.pose_at(30.0, 0.0);
    let (u, v) = to_px(p.x, p.y);
    stamp(u, v, r + 2.0, [40, 160, 40], &mut img);
    let mut out = Vec::new();
    use image::ImageEncoder;
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(&img, size, size, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::Image(e.to_string()))?;
    Ok(out)
}
