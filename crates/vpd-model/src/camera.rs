//! The front camera: a pinhole ([`Intrinsics`]) mounted on the car, in two forms: [`Camera`], at a
//! height and pitch, what vpd-sim renders with (closed-form ray casting), and [`RoadCamera`], in
//! any pose (a log's /tf) with the road-plane homography the lane post-processing reads masks
//! through; `RoadCamera::mounted` turns the first into the second.
//!
//! Pixel coordinates follow OpenCV (and the K of foxglove.CameraCalibration): the centre of pixel
//! column `i` is at u = i. Boxes in vpd.Boxes2D use the image's top-left corner as origin, so a
//! box edge at u in K's coordinates is at u + 0.5 there.
//!
//! Frames: `base_link` is ISO 8855 (x forward, y left, z up) on the ground under the car's centre
//! of gravity. `camera_front` is the optical frame (z forward, x right, y down). Its orientation
//! in base_link, for a pitch `theta` (positive looking down), has the columns
//! x_c = (0, -1, 0), y_c = (-sin theta, 0, -cos theta), z_c = (cos theta, 0, -sin theta).

use nalgebra::{Matrix3, Vector3};

/// A pinhole's intrinsics: the image size they belong to, focal lengths and principal point in
/// pixels (K of foxglove.CameraCalibration). Every camera of vpd has these: the sim's mounted one
/// below and the lane post-processing's, posed from a log's /tf.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels with a horizontal field of view of `hfov_deg`, the principal point at the
    /// image's centre.
    pub fn with_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let f = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        Intrinsics {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * (width as f64 - 1.0),
            cy: 0.5 * (height as f64 - 1.0),
        }
    }

    /// The same pinhole for the image resized to `w` x `h` (pixel centres at integer
    /// coordinates, as ROS and OpenCV).
    pub fn scaled(&self, w: u32, h: u32) -> Self {
        let sx = w as f64 / self.width as f64;
        let sy = h as f64 / self.height as f64;
        Intrinsics {
            width: w,
            height: h,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// K row-major (3x3).
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }
}

/// The front camera: a pinhole mounted at `mount_x` ahead of base_link, `mount_height` above the
/// road, pitched `pitch` down. What vpd-sim renders with and writes as calibration and /tf.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Camera {
    #[serde(flatten)]
    pub intrinsics: Intrinsics,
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
        Camera {
            intrinsics: Intrinsics::with_hfov(width, height, DEFAULT_HFOV_DEG),
            mount_x: 0.0,
            mount_height: 1.3,
            pitch: 4f64.to_radians(),
        }
    }

    /// Row (K coordinates) of the horizon.
    pub fn horizon_v(&self) -> f64 {
        self.intrinsics.cy - self.intrinsics.fy * self.pitch.tan()
    }

    /// Where the ray through pixel (u, v) meets the ground, in base_link (x forward, y left), or
    /// None above the horizon.
    #[inline]
    pub fn ground_point(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        let k = &self.intrinsics;
        let a = (u - k.cx) / k.fx;
        let b = (v - k.cy) / k.fy;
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
        let k = &self.intrinsics;
        (k.cx + k.fx * xc / zc, k.cy + k.fy * yc / zc, zc)
    }

    /// K row-major (3x3).
    pub fn k(&self) -> [f64; 9] {
        self.intrinsics.k()
    }

    /// The optical frame's axes in base_link (rows of R, p_base = R p_cam + mount): the
    /// columns are x_c = (0, -1, 0), y_c = (-sin pitch, 0, -cos pitch), z_c = (cos pitch, 0,
    /// -sin pitch).
    pub fn optical_rotation(&self) -> [[f64; 3]; 3] {
        optical_rotation(self.pitch)
    }
}

/// Rotation of an optical frame (z forward, x right, y down) pitched down by `pitch` rad on
/// base_link (x forward, y left, z up), rows of R with p_base = R p_cam.
pub fn optical_rotation(pitch: f64) -> [[f64; 3]; 3] {
    let (s, c) = pitch.sin_cos();
    [[0.0, -s, c], [-1.0, 0.0, 0.0], [0.0, -c, -s]]
}

/// The pinhole in any pose on the car (a log's /tf), with its road-plane homography: what the
/// lane post-processing reads a mask through. Bird's-eye-view (BEV) coordinates: x forward and y
/// to the left, metres, from the camera's ground point (the point of the road plane under the
/// camera), as vpd.LanePolynomial.
#[derive(Debug, Clone)]
pub struct RoadCamera {
    pub intrinsics: Intrinsics,
    /// Camera (optical frame) orientation in base_link: p_base = r * p_cam + t.
    pub r: Matrix3<f64>,
    /// Camera position in base_link, metres (z = height above the road).
    pub t: Vector3<f64>,
    /// BEV (camera ground point, homogeneous) -> pixel.
    ground_to_image: Matrix3<f64>,
    image_to_ground: Matrix3<f64>,
}

impl RoadCamera {
    /// From intrinsics and the camera's pose on the car. Fails when the camera does not see the road
    /// plane (the homography is singular).
    pub fn new(intrinsics: Intrinsics, r: Matrix3<f64>, t: Vector3<f64>) -> Result<RoadCamera, String> {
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
        Ok(RoadCamera {
            intrinsics,
            r,
            t,
            ground_to_image,
            image_to_ground,
        })
    }

    /// Rotation of an optical frame pitched down by `pitch` rad (positive = nose down) on base_link
    /// (x forward, y left, z up): [`optical_rotation`], as a matrix.
    pub fn optical_rotation(pitch: f64) -> Matrix3<f64> {
        let r = optical_rotation(pitch);
        Matrix3::from_fn(|i, j| r[i][j])
    }

    /// The pitched camera `c` (the one vpd-sim renders with and writes) in this form.
    pub fn mounted(c: &Camera) -> Result<RoadCamera, String> {
        RoadCamera::new(
            c.intrinsics,
            Self::optical_rotation(c.pitch),
            Vector3::new(c.mount_x, 0.0, c.mount_height),
        )
    }

    /// The camera assumed for logs without calibration: vpd-sim's ([`Camera::default`]: 228 x
    /// 228, 60 deg horizontal field of view, 1.3 m high at base_link, pitched 4 deg down), the
    /// camera every shipped model was trained on, so its masks are read through the geometry they
    /// were learnt in.
    pub fn default_front() -> RoadCamera {
        RoadCamera::mounted(&Camera::default()).expect("valid default camera")
    }

    /// The same camera for an image resized from width x height to `w` x `h` (pixel centres at
    /// integer coordinates, as ROS/OpenCV).
    pub fn scaled(&self, w: u32, h: u32) -> RoadCamera {
        if w == self.intrinsics.width && h == self.intrinsics.height {
            return self.clone();
        }
        RoadCamera::new(self.intrinsics.scaled(w, h), self.r, self.t).expect("scaling keeps a valid camera")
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
