//! Reading and decoding frames (PNG or JPEG, 8-bit colour) into packed RGB.

use std::borrow::Cow;
use std::io::Cursor;
use std::path::Path;

/// A decoded frame: packed `R, G, B` bytes, row-major, `height * width * 3` long.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage<'a> {
    pub width: usize,
    pub height: usize,
    /// Owned when decoded here; borrowed when it is a caller's buffer (a numpy array), so
    /// frames already in memory are processed without a copy.
    pub data: Cow<'a, [u8]>,
}

impl RgbImage<'static> {
    /// Wrap packed RGB bytes; `None` when the length does not match `width * height * 3`.
    pub fn from_raw(width: usize, height: usize, data: Vec<u8>) -> Option<Self> {
        (data.len() == width * height * 3).then_some(Self {
            width,
            height,
            data: Cow::Owned(data),
        })
    }

    /// A uniform image of one colour.
    pub fn filled(width: usize, height: usize, rgb: [u8; 3]) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&rgb);
        }
        Self {
            width,
            height,
            data: Cow::Owned(data),
        }
    }
}

impl<'a> RgbImage<'a> {
    /// Borrow packed RGB bytes; `None` when the length does not match `width * height * 3`.
    pub fn borrowed(width: usize, height: usize, data: &'a [u8]) -> Option<Self> {
        (data.len() == width * height * 3).then_some(Self {
            width,
            height,
            data: Cow::Borrowed(data),
        })
    }
}

/// Why a frame could not be turned into an image.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReadFailure {
    /// The file could not be read (missing, permissions).
    Read(String),
    /// The bytes are not a decodable PNG/JPEG (corrupt, truncated, other format).
    Decode(String),
}

/// Decode PNG or JPEG bytes (format sniffed from the magic bytes) to RGB8.
///
/// Grey, RGBA and 16-bit images are converted; the caller decides whether a grey frame is usable.
pub fn decode(bytes: &[u8]) -> Result<RgbImage<'static>, ReadFailure> {
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ReadFailure::Decode(e.to_string()))?;
    if !matches!(
        reader.format(),
        Some(image::ImageFormat::Png) | Some(image::ImageFormat::Jpeg)
    ) {
        return Err(ReadFailure::Decode("not a PNG or JPEG file".into()));
    }
    let img = reader
        .decode()
        .map_err(|e| ReadFailure::Decode(e.to_string()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb = match img {
        image::DynamicImage::ImageRgb8(buf) => buf.into_raw(),
        other => other.into_rgb8().into_raw(),
    };
    Ok(RgbImage {
        width: w,
        height: h,
        data: Cow::Owned(rgb),
    })
}

/// Read and decode one frame file.
pub fn read_image(path: &Path) -> Result<RgbImage<'static>, ReadFailure> {
    let bytes =
        std::fs::read(path).map_err(|e| ReadFailure::Read(format!("{}: {e}", path.display())))?;
    decode(&bytes)
}

/// `(width, height)` px from the file header only (no full decode).
pub fn image_size(path: &Path) -> crate::Result<(usize, usize)> {
    let reader = image::ImageReader::open(path)
        .map_err(|source| crate::Error::Io {
            path: path.to_path_buf(),
            source,
        })?
        .with_guessed_format()
        .map_err(|source| crate::Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let (w, h) = reader.into_dimensions().map_err(|e| crate::Error::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok((w as usize, h as usize))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.to_vec())
            .unwrap();
        buf.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn png_round_trip_is_lossless() {
        let mut img = RgbImage::filled(17, 9, [10, 20, 30]);
        img.data.to_mut()[3 * 40] = 250;
        let back = decode(&png_bytes(&img)).unwrap();
        assert_eq!(back, img);
    }

    #[test]
    fn truncated_and_garbage_bytes_are_decode_failures() {
        let bytes = png_bytes(&RgbImage::filled(64, 48, [1, 2, 3]));
        assert!(matches!(
            decode(&bytes[..bytes.len() / 2]),
            Err(ReadFailure::Decode(_))
        ));
        assert!(matches!(
            decode(b"hello world"),
            Err(ReadFailure::Decode(_))
        ));
        assert!(matches!(decode(&[]), Err(ReadFailure::Decode(_))));
    }

    #[test]
    fn missing_file_is_a_read_failure() {
        assert!(matches!(
            read_image(Path::new("/nonexistent/x.png")),
            Err(ReadFailure::Read(_))
        ));
    }
}
