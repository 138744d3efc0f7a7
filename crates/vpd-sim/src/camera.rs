//! The front camera as vpd-sim writes it: foxglove.CameraCalibration and the base_link ->
//! camera_front transform of vpd-model's camera (the one the renderer draws with), so that what a
//! log says of its camera is what made its frames.

pub use vpd_model::camera::{Camera, DEFAULT_HFOV_DEG};
use vpd_msgs::foxglove::{CameraCalibration, FrameTransforms};

pub const CAMERA_FRAME: &str = "camera_front";
pub const BASE_FRAME: &str = "base_link";

/// The camera as messages (vpd-model has no I/O).
pub trait CameraMsgs {
    fn calibration(&self, t_ns: u64) -> CameraCalibration;
    /// Rotation of camera_front in base_link as a quaternion (x, y, z, w).
    fn rotation_quaternion(&self) -> [f64; 4];
    /// base_link -> camera_front: the same mounting transform `vpd ingest --calib` writes.
    fn transform(&self, t_ns: u64) -> FrameTransforms;
}

impl CameraMsgs for Camera {
    fn calibration(&self, t_ns: u64) -> CameraCalibration {
        vpd_log::ingest::camera_calibration(
            t_ns,
            CAMERA_FRAME,
            self.intrinsics.width,
            self.intrinsics.height,
            self.k(),
            &[0.0; 5],
            "plumb_bob",
        )
    }

    fn rotation_quaternion(&self) -> [f64; 4] {
        let q = self.transform(0).transforms[0].rotation.unwrap_or_default();
        [q.x, q.y, q.z, q.w]
    }

    fn transform(&self, t_ns: u64) -> FrameTransforms {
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
