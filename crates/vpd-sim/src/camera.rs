//! The front camera: a pinhole with intrinsics, mounted on the car at a height and pitch.
//!
//! Pixel coordinates follow OpenCV (and the K of foxglove.CameraCalibration): the centre of pixel
//! column `i` is at u = i. Boxes in vpd.Boxes2D use the image's top-left corner as origin, so a
//! box edge at u in K's coordinates is at u + 0.5 there.
//!
//! Frames: `base_link` is ISO 8855 (x forward, y left, z up) on the ground under the car's centre
//! of gravity. `camera_front` is the optical frame (z forward, x right, y down). Its orientation
//! in base_link, for a pitch `theta` (positive looking down), has the columns
//! x_c = (0, -1, 0), y_c = (-sin theta, 0, -cos theta), z_c = (cos theta, 0, -sin theta).

use vpd_msgs::foxglove::{CameraCalibration, FrameTransforms};

pub const CAMERA_FRAME: &str = "camera_front";
pub const BASE_FRAME: &str = "base_link";

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Mounting: metres forward of base_link, height above the ground, pitch down (rad).
    pub mount_x: f64,
    pub mount_height: f64,
    pub pitch: f64,
}

/// Horizontal field of view of the default camera, degrees.
pub const DEFAULT_HFOV_DEG: f64 = 60.0;

impl Default for Camera {
    fn default() -> Self {
        Camera::with_size(228, 228)
    }
}

impl Camera {
    /// The default camera (60 degree horizontal field of view, 1.3 m high, pitched 4 degrees
    /// down) at another resolution: the field of view is kept.
    pub fn with_size(width: u32, height: u32) -> Self {
        let f = 0.5 * width as f64 / (0.5 * DEFAULT_HFOV_DEG.to_radians()).tan();
        Camera {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * (width as f64 - 1.0),
            cy: 0.5 * (height as f64 - 1.0),
            mount_x: 0.0,
            mount_height: 1.3,
            pitch: 4f64.to_radians(),
        }
    }

    /// Row (K coordinates) of the horizon.
    pub fn horizon_v(&self) -> f64 {
        self.cy - self.fy * self.pitch.tan()
    }

    /// Where the ray through pixel (u, v) meets the ground, in base_link (x forward, y left), or
    /// None above the horizon.
    #[inline]
    pub fn ground_point(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let a = (u - self.cx) / self.fx;
        let b = (v - self.cy) / self.fy;
        let (s, c) = self.pitch.sin_cos();
        let den = b * c + s;
        if den <= 1e-9 {
            return None;
        }
        let t = self.mount_height / den;
        Some((self.mount_x + t * (c - b * s), -t * a))
    }

    /// Projects a point in base_link (x forward, y left, z up) to pixel (u, v) and its depth
    /// along the optical axis.
    #[inline]
    pub fn project(&self, x: f64, y: f64, z: f64) -> (f64, f64, f64) {
        let (s, c) = self.pitch.sin_cos();
        let xr = x - self.mount_x;
        let zr = z - self.mount_height;
        let xc = -y;
        let yc = -s * xr - c * zr;
        let zc = c * xr - s * zr;
        (self.cx + self.fx * xc / zc, self.cy + self.fy * yc / zc, zc)
    }

    /// K row-major (3x3).
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    pub fn calibration(&self, t_ns: u64) -> CameraCalibration {
        vpd_log::ingest::camera_calibration(
            t_ns,
            CAMERA_FRAME,
            self.width,
            self.height,
            self.k(),
            &[0.0; 5],
            "plumb_bob",
        )
    }

    /// Rotation of camera_front in base_link as a quaternion (x, y, z, w).
    pub fn rotation_quaternion(&self) -> [f64; 4] {
        let q = self.transform(0).transforms[0].rotation.unwrap_or_default();
        [q.x, q.y, q.z, q.w]
    }

    /// base_link -> camera_front: the same mounting transform `vpd ingest --calib` writes.
    pub fn transform(&self, t_ns: u64) -> FrameTransforms {
        vpd_log::ingest::camera_mount(t_ns, CAMERA_FRAME, self.mount_x, self.mount_height, self.pitch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotates v by quaternion q (x, y, z, w).
    fn qrot(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
        let [x, y, z, w] = q;
        let m = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
    }

    #[test]
    fn optical_axes_in_base_link() {
        let cam = Camera::default();
        let q = cam.rotation_quaternion();
        let (s, c) = cam.pitch.sin_cos();
        let z = qrot(q, [0.0, 0.0, 1.0]);
        let x = qrot(q, [1.0, 0.0, 0.0]);
        let y = qrot(q, [0.0, 1.0, 0.0]);
        let close = |a: [f64; 3], b: [f64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12);
        assert!(close(z, [c, 0.0, -s]), "optical axis forward and down: {z:?}");
        assert!(close(x, [0.0, -1.0, 0.0]), "image x is the car's right: {x:?}");
        assert!(close(y, [-s, 0.0, -c]), "image y is down: {y:?}");
    }

    #[test]
    fn project_inverts_ground_point() {
        let cam = Camera::default();
        for (u, v) in [(10.0, 200.0), (113.5, 150.0), (220.0, 227.0), (50.0, 120.0)] {
            let (x, y) = cam.ground_point(u, v).unwrap();
            let (u2, v2, z) = cam.project(x, y, 0.0);
            assert!(z > 0.0 && (u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9);
        }
        assert!(cam.ground_point(100.0, cam.horizon_v() - 1.0).is_none());
        // The road is seen to far beyond 40 m above the bottom half.
        let (x, _) = cam.ground_point(113.5, 130.0).unwrap();
        assert!(x > 8.0 && x < 40.0, "{x}");
    }
}
