//! Pre-processing: a JPEG or PNG frame to the model's input, planar RGB float32 in [0,1] at
//! 228 x 228.
//!
//! Resizing (only when the frame is not already 228 x 228) uses a triangle (bilinear) filter whose
//! support widens with the shrink factor, as PIL's `Image.resize(..., BILINEAR)`: shrinking a
//! 1280 x 720 highway frame by 5.6x with plain 2x2 bilinear taps would alias the lane markings away.
//! The aspect ratio is not kept (the model was trained on square frames; the calibration is scaled
//! per axis accordingly, see [`crate::camera::Camera::scaled`]).
use crate::runtime::INPUT_SIZE;

/// What a decoded frame was before resizing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    pub width: u32,
    pub height: u32,
}

/// Decodes `data` (JPEG or PNG, sniffed from the bytes; `format` is the CompressedImage's hint) into
/// `out` (3 x 228 x 228, planar RGB in [0,1]).
pub fn decode_into(data: &[u8], format: &str, out: &mut [f32]) -> Result<FrameInfo, String> {
    debug_assert_eq!(out.len(), 3 * INPUT_SIZE * INPUT_SIZE);
    let fmt = image::guess_format(data).map_err(|_| {
        format!(
            "not a JPEG or PNG image (format field {format:?}, {} bytes, starts {:02x?})",
            data.len(),
            &data[..data.len().min(4)]
        )
    })?;
    if !matches!(fmt, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(format!("image is {fmt:?}, expected JPEG or PNG"));
    }
    let img =
        image::load_from_memory_with_format(data, fmt).map_err(|e| format!("corrupt {fmt:?} image: {e}"))?;
    let info = FrameInfo {
        width: img.width(),
        height: img.height(),
    };
    if info.width == 0 || info.height == 0 {
        return Err("image has no pixels".into());
    }
    let rgb = img.into_rgb8();
    let s = INPUT_SIZE as u32;
    let rgb = if rgb.width() == s && rgb.height() == s {
        rgb
    } else {
        image::imageops::resize(&rgb, s, s, image::imageops::FilterType::Triangle)
    };
    rgb_to_planar(rgb.as_raw(), out);
    Ok(info)
}

/// Interleaved RGB8 (228 x 228) to planar float in [0,1].
pub fn rgb_to_planar(rgb: &[u8], out: &mut [f32]) {
    let n = INPUT_SIZE * INPUT_SIZE;
    let (r, rest) = out.split_at_mut(n);
    let (g, b) = rest.split_at_mut(n);
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        r[i] = px[0] as f32 / 255.0;
        g[i] = px[1] as f32 / 255.0;
        b[i] = px[2] as f32 / 255.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
        let mut v = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut v), image::ImageFormat::Png)
            .unwrap();
        v
    }

    #[test]
    fn planar_rgb_in_unit_range() {
        let data = png(228, 228, |x, y| [x as u8, y as u8, 255]);
        let mut out = vec![0.0; 3 * 228 * 228];
        let info = decode_into(&data, "png", &mut out).unwrap();
        assert_eq!(
            info,
            FrameInfo {
                width: 228,
                height: 228
            }
        );
        let n = 228 * 228;
        // pixel (x=10, y=20)
        let i = 20 * 228 + 10;
        assert_eq!(out[i], 10.0 / 255.0);
        assert_eq!(out[n + i], 20.0 / 255.0);
        assert_eq!(out[2 * n + i], 1.0);
    }

    #[test]
    fn resizes_other_sizes() {
        let data = png(640, 360, |_, _| [128, 64, 0]);
        let mut out = vec![0.0; 3 * 228 * 228];
        let info = decode_into(&data, "png", &mut out).unwrap();
        assert_eq!(info.width, 640);
        assert!((out[1000] - 128.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn corrupt_frames_are_errors() {
        let mut out = vec![0.0; 3 * 228 * 228];
        assert!(decode_into(b"garbage", "jpeg", &mut out)
            .unwrap_err()
            .contains("not a JPEG or PNG"));
        let mut data = png(228, 228, |_, _| [1, 2, 3]);
        data.truncate(60);
        assert!(decode_into(&data, "png", &mut out)
            .unwrap_err()
            .contains("corrupt"));
    }
}
