//! The camera of the lane post-processing: vpd-model's [`RoadCamera`](vpd_model::camera::RoadCamera)
//! (a pinhole in any pose on the car, with the road-plane homography that gives the bird's-eye
//! view), and here its construction from a log's messages: intrinsics from
//! foxglove.CameraCalibration, the pose from /tf (Foxglove/ROS optical frame: z forward, x right,
//! y down).
use nalgebra::{UnitQuaternion, Vector3};
pub use vpd_model::camera::{Intrinsics, RoadCamera as Camera};
use vpd_msgs::foxglove::{CameraCalibration, FrameTransform};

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
        let a = from_msgs(&calib, &tf).unwrap();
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
