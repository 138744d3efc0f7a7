//! The camera model of the lane post-processing: a pinhole camera (intrinsics from
//! foxglove.CameraCalibration) mounted on the car (pose from /tf, Foxglove/ROS optical frame:
//! z forward, x right, y down), and the homography between the road plane and the image that gives
//! the bird's-eye view (BEV).
//!
//! BEV coordinates: x forward and y to the left, metres, from the camera's ground point (the point
//! of the road plane under the camera), as vpd.LanePolynomial.
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use vpd_model::camera::Intrinsics;
use vpd_msgs::foxglove::{CameraCalibration, FrameTransform};

/// vpd-model's pinhole in any pose on the car, with its road-plane homography.
#[derive(Debug, Clone)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    /// Camera (optical frame) orientation in base_link: p_base = r * p_cam + t.
    pub r: Matrix3<f64>,
    /// Camera position in base_link, metres (z = height above the road).
    pub t: Vector3<f64>,
    /// BEV (camera ground point, homogeneous) -> pixel.
    ground_to_image: Matrix3<f64>,
    image_to_ground: Matrix3<f64>,
}

impl Camera {
    /// From intrinsics and the camera's pose on the car. Fails when the camera does not see the road
    /// plane (the homography is singular).
    pub fn new(intrinsics: Intrinsics, r: Matrix3<f64>, t: Vector3<f64>) -> Result<Camera, String> {
        let Intrinsics { fx, fy, cx, cy, .. } = intrinsics;
        if !(fx > 0.0 && fy > 0.0) {
            return Err(format!("focal lengths fx={fx}, fy={fy}: expected positive"));
        }
        if t.z <= 0.0 {
            return Err(format!(
                "camera height {} m above base_link: expected positive",
                t.z
            ));
        }
        let kmat = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
        let rt = r.transpose();
        // A road point P = (X, Y, 0) in base_link is at R^T (P - t) in the camera; with X = x + t.x
        // and Y = y + t.y (BEV from the ground point), P - t = x e1 + y e2 - t.z e3.
        let mut m = Matrix3::zeros();
        m.set_column(0, &(rt * Vector3::x()));
        m.set_column(1, &(rt * Vector3::y()));
        m.set_column(2, &(rt * Vector3::new(0.0, 0.0, -t.z)));
        let ground_to_image = kmat * m;
        let image_to_ground = ground_to_image
            .try_inverse()
            .ok_or_else(|| "camera does not see the road plane".to_string())?;
        Ok(Camera {
            intrinsics,
            r,
            t,
            ground_to_image,
            image_to_ground,
        })
    }

    /// Rotation of an optical frame pitched down by `pitch` rad (positive = nose down) on base_link
    /// (x forward, y left, z up): vpd-model's, as a matrix.
    pub fn optical_rotation(pitch: f64) -> Matrix3<f64> {
        let r = vpd_model::camera::optical_rotation(pitch);
        Matrix3::from_fn(|i, j| r[i][j])
    }

    /// A camera mounted as vpd-model describes it (the one vpd-sim renders with and writes).
    pub fn mounted(c: &vpd_model::camera::Camera) -> Result<Camera, String> {
        Camera::new(
            c.intrinsics,
            Self::optical_rotation(c.pitch),
            Vector3::new(c.mount_x, 0.0, c.mount_height),
        )
    }

    /// From the log's messages. `tf` is the base_link -> camera transform (None: camera at base_link
    /// height 0 is rejected, so callers pass the one found in /tf).
    pub fn from_msgs(calib: &CameraCalibration, tf: &FrameTransform) -> Result<Camera, String> {
        if calib.width == 0 || calib.height == 0 {
            return Err(format!(
                "calibration image size {}x{}: expected the camera frames' size",
                calib.width, calib.height
            ));
        }
        if calib.k.len() != 9 {
            return Err(format!(
                "calibration K has {} values, expected 9 (3x3 row-major)",
                calib.k.len()
            ));
        }
        let k = Intrinsics {
            width: calib.width,
            height: calib.height,
            fx: calib.k[0],
            fy: calib.k[4],
            cx: calib.k[2],
            cy: calib.k[5],
        };
        let tr = tf.translation.unwrap_or_default();
        let q = tf.rotation.ok_or("transform has no rotation")?;
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z));
        let r = uq.to_rotation_matrix().into_inner();
        Camera::new(k, r, Vector3::new(tr.x, tr.y, tr.z))
    }

    /// The camera assumed for logs without calibration: vpd-sim's (vpd-model's default: 228 x
    /// 228, 60 deg horizontal field of view, 1.3 m high at base_link, pitched 4 deg down), the
    /// camera every shipped model was trained on, so its masks are read through the geometry they
    /// were learnt in.
    pub fn default_front() -> Camera {
        Camera::mounted(&vpd_model::camera::Camera::default()).expect("valid default camera")
    }

    /// The same camera for an image resized from width x height to `w` x `h` (pixel centres at
    /// integer coordinates, as ROS/OpenCV).
    pub fn scaled(&self, w: u32, h: u32) -> Camera {
        if w == self.intrinsics.width && h == self.intrinsics.height {
            return self.clone();
        }
        Camera::new(self.intrinsics.scaled(w, h), self.r, self.t).expect("scaling keeps a valid camera")
    }

    /// Pixel of a BEV road point; None when the point is behind the camera.
    pub fn ground_to_image(&self, x: f64, y: f64) -> Option<(f64, f64)> {
        let p = self.ground_to_image * Vector3::new(x, y, 1.0);
        (p.z > 1e-9).then(|| (p.x / p.z, p.y / p.z))
    }

    /// BEV road point seen at a pixel; None above the horizon.
    pub fn image_to_ground(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let g = self.image_to_ground * Vector3::new(u, v, 1.0);
        if g.z.abs() < 1e-12 {
            return None;
        }
        let (x, y) = (g.x / g.z, g.y / g.z);
        // Above the horizon the ray meets the plane behind the camera: check by reprojecting.
        self.ground_to_image(x, y).map(|_| (x, y))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_geometry() {
        let cam = Camera::default_front();
        let m = vpd_model::camera::Camera::default();
        // A point straight ahead projects onto the image's centre column.
        let (u, v) = cam.ground_to_image(10.0, 0.0).unwrap();
        assert!((u - m.intrinsics.cx).abs() < 1e-9, "u {u}");
        // Depression angle: the mount's height at 10 m ahead of it, less the pitch.
        let want = m.intrinsics.cy
            + cam.intrinsics.fy * ((m.mount_height / (10.0 - m.mount_x)).atan() - m.pitch).tan();
        assert!((v - want).abs() < 1e-6, "v {v} want {want}");
        // Points to the left are left in the image.
        let (ul, _) = cam.ground_to_image(10.0, 2.0).unwrap();
        assert!(ul < u);
        let (x, y) = cam.image_to_ground(ul, v).unwrap();
        assert!((x - 10.0).abs() < 1e-9 && (y - 2.0).abs() < 1e-9);
        // Above the horizon nothing is on the road.
        assert!(cam.image_to_ground(m.intrinsics.cx, 10.0).is_none());
    }

    #[test]
    fn from_quaternion_matches_rotation() {
        let r = Camera::optical_rotation(0.1);
        let q = UnitQuaternion::from_matrix(&r);
        let calib = CameraCalibration {
            width: 228,
            height: 228,
            k: vec![200.0, 0.0, 113.5, 0.0, 200.0, 113.5, 0.0, 0.0, 1.0],
            ..Default::default()
        };
        let tf = FrameTransform {
            translation: Some(vpd_msgs::foxglove::Vector3 {
                x: 1.0,
                y: 0.0,
                z: 1.3,
            }),
            rotation: Some(vpd_msgs::foxglove::Quaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            }),
            ..Default::default()
        };
        let a = Camera::from_msgs(&calib, &tf).unwrap();
        let b = Camera::new(
            Intrinsics {
                width: 228,
                height: 228,
                fx: 200.0,
                fy: 200.0,
                cx: 113.5,
                cy: 113.5,
            },
            r,
            Vector3::new(1.0, 0.0, 1.3),
        )
        .unwrap();
        let (ua, va) = a.ground_to_image(8.0, -1.0).unwrap();
        let (ub, vb) = b.ground_to_image(8.0, -1.0).unwrap();
        assert!((ua - ub).abs() < 1e-9 && (va - vb).abs() < 1e-9);
    }
}
