//! Lane masks rendered from a known road geometry through the camera model: ground truth for the
//! post-processing tests and input for `vpd bench perception`'s post-processing timing, without
//! depending on the simulator.
use crate::camera::Camera;
use crate::runtime::INPUT_SIZE;

/// A road of constant curvature seen from the car.
#[derive(Debug, Clone, Copy)]
pub struct Road {
    /// Car offset from the lane centre, metres, positive left.
    pub offset_m: f64,
    /// Car heading relative to the road, rad, positive counter-clockwise.
    pub heading_rad: f64,
    /// Road curvature, 1/m, positive left.
    pub curvature: f64,
    pub lane_width_m: f64,
    /// Left line dashed (3 m painted, 9 m gap), right line solid.
    pub dashed_left: bool,
    /// Marking width, metres.
    pub marking_m: f64,
}

impl Default for Road {
    fn default() -> Self {
        Road {
            offset_m: 0.0,
            heading_rad: 0.0,
            curvature: 0.0,
            lane_width_m: 4.0,
            dashed_left: true,
            marking_m: 0.15,
        }
    }
}

/// Renders the two ego-lane lines into `mask` (228 x 228 mono8, 255 on the lines); `cam` is the
/// 228 x 228 camera. The car's reference point (base_link) is at s = 0.
pub fn render_mask(cam: &Camera, road: &Road, mask: &mut [u8]) {
    mask.fill(0);
    render_line(cam, road, true, mask);
    render_line(cam, road, false, mask);
}

/// Adds one of the two lines (`left`, else the right one) to `mask`.
pub fn render_line(cam: &Camera, road: &Road, left: bool, mask: &mut [u8]) {
    let k = road.curvature;
    let (sh, ch) = road.heading_rad.sin_cos();
    {
        let side = if left { 1.0f64 } else { -1.0 };
        let e0 = side * road.lane_width_m / 2.0;
        let mut s: f64 = -3.0;
        while s < 80.0 {
            let painted = !(side > 0.0 && road.dashed_left) || (s + 100.0).rem_euclid(12.0) < 3.0;
            if painted {
                // Centreline point and normal at arc length s (road frame: car's projection at the
                // origin, x along the road).
                let (a, b) = ((k * s).sin(), (k * s).cos());
                let (cx, cy) = if k.abs() < 1e-12 {
                    (s, 0.0)
                } else {
                    (a / k, (1.0 - b) / k)
                };
                let mut e = e0 - road.marking_m / 2.0;
                while e <= e0 + road.marking_m / 2.0 + 1e-9 {
                    let (rx, ry) = (cx - a * e, cy + b * e - road.offset_m);
                    // Road frame -> car frame (rotate by -heading), then BEV from the camera's ground point.
                    let (x, y) = (ch * rx + sh * ry, -sh * rx + ch * ry);
                    if let Some((u, v)) = cam.ground_to_image(x - cam.t.x, y - cam.t.y) {
                        let (u, v) = (u.round(), v.round());
                        if u >= 0.0 && v >= 0.0 && u < INPUT_SIZE as f64 && v < INPUT_SIZE as f64 {
                            mask[v as usize * INPUT_SIZE + u as usize] = 255;
                        }
                    }
                    e += 0.02;
                }
            }
            s += 0.02;
        }
    }
}
