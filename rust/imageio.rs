//! Reading and decoding frames (PNG or JPEG, 8-bit colour) into packed RGB.

use std::borrow::Cow;
use std::io::Cursor;
use std::path::Path;

use image::ImageDecoder;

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

/// Largest decoded frame accepted, bytes: a corrupt or hostile header cannot make us allocate
/// more than this (the `image` crate's own default allocation limit).
pub const MAX_DECODED_BYTES: u64 = 512 * 1024 * 1024;

/// Decode PNG or JPEG bytes (format sniffed from the magic bytes) to RGB8 in `pixels`, reusing
/// its allocation; returns `(width, height)` px.
///
/// Grey, RGBA and 16-bit images are converted; the caller decides whether a grey frame is usable.
pub fn decode_into(bytes: &[u8], pixels: &mut Vec<u8>) -> Result<(usize, usize), ReadFailure> {
    let err = |e: image::ImageError| ReadFailure::Decode(e.to_string());
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ReadFailure::Decode(e.to_string()))?;
    match reader.format() {
        // The JPEG decoder pads a truncated scan with grey and decodes it as "ok": check the
        // marker structure first, so a cut or corrupt file is a decode failure, not a frame.
        Some(image::ImageFormat::Jpeg) => check_jpeg_structure(bytes)?,
        Some(image::ImageFormat::Png) => {}
        _ => return Err(ReadFailure::Decode("not a PNG or JPEG file".into())),
    }
    let decoder = reader.into_decoder().map_err(err)?;
    let (w, h) = decoder.dimensions();
    let (w, h) = (w as usize, h as usize);
    if decoder.total_bytes() > MAX_DECODED_BYTES {
        return Err(ReadFailure::Decode(format!(
            "{w}x{h} image is larger than {} MiB decoded",
            MAX_DECODED_BYTES >> 20
        )));
    }
    if decoder.color_type() == image::ColorType::Rgb8 {
        // `resize` only writes bytes beyond the current length: a reused buffer of the right
        // size is neither zeroed nor reallocated, and the decoder overwrites every byte.
        pixels.resize(w * h * 3, 0);
        decoder.read_image(pixels).map_err(err)?;
    } else {
        let rgb = image::DynamicImage::from_decoder(decoder)
            .map_err(err)?
            .into_rgb8();
        pixels.clear();
        pixels.extend_from_slice(rgb.as_raw());
    }
    Ok((w, h))
}

/// Walk a JPEG's marker segments (ITU-T T.81 B.1): SOI, header segments with their lengths,
/// each scan's entropy-coded data up to the next marker, and EOI.
///
/// Fails on a file cut short (a segment running past the end, or no EOI after the last scan:
/// the decoders fill the missing rows silently), a scan-less file, or a reserved marker code
/// inside the data (a corrupt byte where `0xFF` must be followed by `0x00`, `RSTn` or a
/// marker). Bytes after EOI are allowed (some cameras append data there).
pub fn check_jpeg_structure(bytes: &[u8]) -> Result<(), ReadFailure> {
    let n = bytes.len();
    let bad = |what: String| Err(ReadFailure::Decode(format!("corrupt JPEG: {what}")));
    let truncated = |at: usize| {
        Err(ReadFailure::Decode(format!(
            "truncated JPEG: the data ends at byte {n} with no end-of-image marker \
             (cut short near byte {at})"
        )))
    };
    if n < 4 || bytes[0] != 0xFF || bytes[1] != 0xD8 {
        return bad("no start-of-image marker".into());
    }
    let mut i = 2;
    let mut scans = 0usize;
    loop {
        // Fill bytes (0xFF 0xFF ...) may precede a marker.
        while i < n && bytes[i] == 0xFF && i + 1 < n && bytes[i + 1] == 0xFF {
            i += 1;
        }
        if i + 1 >= n {
            return truncated(i);
        }
        if bytes[i] != 0xFF {
            return bad(format!(
                "expected a marker at byte {i}, found 0x{:02x}",
                bytes[i]
            ));
        }
        let code = bytes[i + 1];
        i += 2;
        match code {
            0xD9 => {
                return if scans == 0 {
                    bad("end-of-image before any scan".into())
                } else {
                    Ok(())
                };
            }
            0xD0..=0xD7 | 0x01 => continue, // RSTn, TEM: no length
            0x02..=0xBF | 0x00 | 0xD8 => {
                return bad(format!("reserved marker 0xff{code:02x} at byte {}", i - 2));
            }
            _ => {}
        }
        if i + 2 > n {
            return truncated(i);
        }
        let len = u16::from_be_bytes([bytes[i], bytes[i + 1]]) as usize;
        if len < 2 {
            return bad(format!("segment length {len} at byte {i}"));
        }
        if i + len > n {
            return truncated(n);
        }
        i += len;
        if code == 0xDA {
            scans += 1;
            // Entropy-coded data: 0xFF is followed by 0x00 (a stuffed byte) or RSTn inside it;
            // anything else ends the scan.
            loop {
                match bytes[i..].iter().position(|&b| b == 0xFF) {
                    None => return truncated(n),
                    Some(k) => i += k,
                }
                if i + 1 >= n {
                    return truncated(n);
                }
                match bytes[i + 1] {
                    0x00 | 0xD0..=0xD7 | 0xFF => i += 2,
                    _ => break,
                }
            }
        }
    }
}

/// Decode PNG or JPEG bytes to a freshly allocated RGB8 image (see [`decode_into`]).
pub fn decode(bytes: &[u8]) -> Result<RgbImage<'static>, ReadFailure> {
    let mut pixels = Vec::new();
    let (width, height) = decode_into(bytes, &mut pixels)?;
    Ok(RgbImage {
        width,
        height,
        data: Cow::Owned(pixels),
    })
}

/// Read and decode one frame file into a freshly allocated image.
pub fn read_image(path: &Path) -> Result<RgbImage<'static>, ReadFailure> {
    let mut buf = FrameBuffer::default();
    buf.read(path)?;
    let FrameBuffer {
        pixels,
        width,
        height,
        ..
    } = buf;
    Ok(RgbImage {
        width,
        height,
        data: Cow::Owned(pixels),
    })
}

/// Buffers for reading frames one after another on one thread: the file's bytes and the decoded
/// pixels, reused from frame to frame.
///
/// Why: a fresh multi-megabyte buffer per frame is mapped, page-faulted, zeroed and unmapped
/// every time (with a TLB shootdown on the other cores at each unmap); with perf on 2 threads
/// that churn cost about as much as all the marker processing after decoding.
#[derive(Debug, Default)]
pub struct FrameBuffer {
    file: Vec<u8>,
    pixels: Vec<u8>,
    width: usize,
    height: usize,
}

impl FrameBuffer {
    /// Read and decode one frame file; the image borrows this buffer until the next read.
    pub fn read(&mut self, path: &Path) -> Result<RgbImage<'_>, ReadFailure> {
        use std::io::Read;
        let read_err = |e: std::io::Error| ReadFailure::Read(format!("{}: {e}", path.display()));
        self.file.clear();
        std::fs::File::open(path)
            .and_then(|mut f| f.read_to_end(&mut self.file))
            .map_err(read_err)?;
        let (w, h) = decode_into(&self.file, &mut self.pixels)?;
        self.width = w;
        self.height = h;
        Ok(RgbImage {
            width: w,
            height: h,
            data: Cow::Borrowed(&self.pixels),
        })
    }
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

    fn jpeg_bytes(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.to_vec())
            .unwrap();
        buf.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg)
            .unwrap();
        out
    }

    fn textured(w: usize, h: usize) -> RgbImage<'static> {
        let data = (0..w * h * 3)
            .map(|i| ((i * 7919) % 251) as u8)
            .collect::<Vec<_>>();
        RgbImage::from_raw(w, h, data).unwrap()
    }

    #[test]
    fn a_jpeg_cut_anywhere_is_a_decode_failure_not_a_grey_padded_frame() {
        let bytes = jpeg_bytes(&textured(96, 64));
        assert!(decode(&bytes).is_ok());
        // Before: from about 75 % of its bytes on, the decoder padded the rest and said "ok".
        for pct in [10, 30, 50, 75, 90, 95, 99] {
            let cut = &bytes[..bytes.len() * pct / 100];
            match decode(cut) {
                Err(ReadFailure::Decode(m)) => assert!(m.contains("truncated JPEG"), "{pct}%: {m}"),
                other => panic!("{pct}%: {other:?}"),
            }
        }
        // Everything but the end-of-image marker.
        assert!(matches!(
            decode(&bytes[..bytes.len() - 2]),
            Err(ReadFailure::Decode(_))
        ));
    }

    #[test]
    fn jpeg_with_bytes_after_its_end_marker_still_decodes() {
        let mut bytes = jpeg_bytes(&textured(32, 16));
        bytes.extend_from_slice(b"camera trailer");
        assert!(decode(&bytes).is_ok());
    }

    #[test]
    fn jpeg_with_a_reserved_marker_in_its_header_is_corrupt() {
        let mut bytes = jpeg_bytes(&textured(32, 16));
        // Replace the first segment's marker (APP0/DQT right after SOI) with a reserved code.
        bytes[3] = 0x05;
        match decode(&bytes) {
            Err(ReadFailure::Decode(m)) => assert!(m.contains("corrupt JPEG"), "{m}"),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_reused_buffer_decodes_each_frame_exactly_whatever_came_before() {
        let dir = std::env::temp_dir().join(format!("gtkit-fb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut big = RgbImage::filled(40, 30, [200, 10, 10]);
        big.data.to_mut()[7] = 99;
        let small = RgbImage::filled(8, 6, [1, 2, 3]);
        let (pb, ps) = (dir.join("big.png"), dir.join("small.png"));
        std::fs::write(&pb, png_bytes(&big)).unwrap();
        std::fs::write(&ps, png_bytes(&small)).unwrap();
        let mut buf = FrameBuffer::default();
        assert_eq!(buf.read(&pb).unwrap(), big);
        assert_eq!(buf.read(&ps).unwrap(), small);
        assert_eq!(buf.read(&pb).unwrap(), big);
        // A failed read leaves no stale image to be mistaken for this frame.
        std::fs::write(&ps, &png_bytes(&small)[..20]).unwrap();
        assert!(matches!(buf.read(&ps), Err(ReadFailure::Decode(_))));
        assert_eq!(buf.read(&pb).unwrap(), big);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn grey_and_rgba_pngs_are_converted_to_rgb() {
        let mut out = Vec::new();
        image::GrayImage::from_raw(3, 2, vec![0, 50, 100, 150, 200, 250])
            .unwrap()
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        let img = decode(&out).unwrap();
        assert_eq!((img.width, img.height), (3, 2));
        assert_eq!(&img.data[3..6], &[50, 50, 50]);
        let mut out = Vec::new();
        image::RgbaImage::from_raw(1, 1, vec![9, 8, 7, 6])
            .unwrap()
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        assert_eq!(&decode(&out).unwrap().data[..], &[9, 8, 7]);
    }

    #[test]
    fn missing_file_is_a_read_failure() {
        assert!(matches!(
            read_image(Path::new("/nonexistent/x.png")),
            Err(ReadFailure::Read(_))
        ));
    }
}
