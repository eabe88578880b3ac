//! Grey images and PNG decoding: 8- or 16-bit, grey or RGB(A), converted to 16-bit luma
//! (Rec. 601 weights) so that 16-bit sensors keep their precision.

/// Errors of image decoding and checking.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot read image {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("cannot decode {what} as PNG")]
    Decode {
        what: String,
        source: ::image::ImageError,
    },
    #[error("{what}: unsupported pixel format {format}")]
    Format { what: String, format: String },
    #[error("{what} is {width}x{height} pixels, expected {expected_width}x{expected_height}")]
    Size {
        what: String,
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("image buffer holds {len} values, {width}x{height} needs {needed}")]
    Buffer {
        len: usize,
        width: u32,
        height: u32,
        needed: usize,
    },
    #[error("cannot encode PNG: {message}")]
    Encode { message: String },
}

/// A 16-bit grey image, row-major.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GrayImage {
    width: u32,
    height: u32,
    data: Vec<u16>,
}

impl GrayImage {
    /// An image from its pixels, row-major.
    pub fn from_vec(width: u32, height: u32, data: Vec<u16>) -> Result<Self, ImageError> {
        let needed = width as usize * height as usize;
        if data.len() != needed {
            return Err(ImageError::Buffer {
                len: data.len(),
                width,
                height,
                needed,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// An image from 8-bit pixels, scaled to 16 bits.
    pub fn from_u8(width: u32, height: u32, data: &[u8]) -> Result<Self, ImageError> {
        Self::from_vec(
            width,
            height,
            data.iter().map(|&p| u16::from(p) * 257).collect(),
        )
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// The pixels, row-major.
    pub fn pixels(&self) -> &[u16] {
        &self.data
    }

    /// Pixel (u, v).
    #[inline]
    pub fn get(&self, u: u32, v: u32) -> u16 {
        self.data[v as usize * self.width as usize + u as usize]
    }

    /// The image as 8-bit grey (high byte).
    pub fn to_u8(&self) -> Vec<u8> {
        self.data.iter().map(|&p| (p >> 8) as u8).collect()
    }

    /// Whether every pixel is an 8-bit value scaled to 16 bits (`p = 257·a`: its high and
    /// low bytes equal), as [`Self::from_u8`] and 8-bit PNGs give.
    pub fn is_eight_bit(&self) -> bool {
        self.data
            .iter()
            .fold(0u16, |a, &p| a | ((p >> 8) ^ (p & 0xff)))
            == 0
    }

    /// This image binned `n` × `n` into `out` (resized to `width / n` × `height / n`; the
    /// columns and rows that fill no block are dropped): each pixel the rounded mean of its
    /// block. An 8-bit image (every pixel a multiple of 257) is averaged in 8-bit steps, so
    /// that it stays one and the matcher keeps its 8-bit lanes.
    pub fn bin_into(&self, n: u32, out: &mut GrayImage) {
        let n = n.max(1) as usize;
        let (w, bw, bh) = (
            self.width as usize,
            self.width as usize / n,
            self.height as usize / n,
        );
        out.width = bw as u32;
        out.height = bh as u32;
        out.data.resize(bw * bh, 0);
        if bw == 0 {
            return;
        }
        let eight_bit = self.is_eight_bit();
        let area = (n * n) as u32;
        let mean = |sum: u32| {
            if eight_bit {
                ((sum / 257 + area / 2) / area * 257) as u16
            } else {
                ((sum + area / 2) / area) as u16
            }
        };
        for (v, row) in out.data.chunks_exact_mut(bw).enumerate() {
            let block_rows = &self.data[n * v * w..(n * v + n) * w];
            if n == 2 {
                bin_rows_2x2(block_rows.split_at(w), eight_bit, row);
                continue;
            }
            for (u, o) in row.iter_mut().enumerate() {
                let sum: u32 = block_rows
                    .chunks_exact(w)
                    .flat_map(|line| &line[n * u..n * u + n])
                    .map(|&p| u32::from(p))
                    .sum();
                *o = mean(sum);
            }
        }
    }

    /// Checks the size against what the camera expects.
    pub fn expect_size(&self, what: &str, width: u32, height: u32) -> Result<(), ImageError> {
        if self.width == width && self.height == height {
            Ok(())
        } else {
            Err(ImageError::Size {
                what: what.to_owned(),
                width: self.width,
                height: self.height,
                expected_width: width,
                expected_height: height,
            })
        }
    }
}

/// One row of 2 × 2 binning: the rounded means of the blocks of rows `upper` and `lower`
/// (as `bin_into`'s, with divisions by constants the compiler turns into shifts and
/// multiplies).
fn bin_rows_2x2((upper, lower): (&[u16], &[u16]), eight_bit: bool, out: &mut [u16]) {
    let pairs = upper.chunks_exact(2).zip(lower.chunks_exact(2));
    let sums =
        pairs.map(|(a, b)| u32::from(a[0]) + u32::from(a[1]) + u32::from(b[0]) + u32::from(b[1]));
    if eight_bit {
        for (o, sum) in out.iter_mut().zip(sums) {
            *o = ((sum / 257 + 2) / 4 * 257) as u16;
        }
    } else {
        for (o, sum) in out.iter_mut().zip(sums) {
            *o = ((sum + 2) / 4) as u16;
        }
    }
}

/// Rec. 601 luma of an RGB pixel (same scale as the inputs).
pub fn luma(r: u32, g: u32, b: u32) -> u16 {
    // Rec. 601 in fixed point (weights sum to 1000).
    ((r * 299 + g * 587 + b * 114 + 500) / 1000) as u16
}

/// Decodes PNG bytes to 16-bit luma; `what` names the source in errors.
pub fn decode_png(bytes: &[u8], what: &str) -> Result<GrayImage, ImageError> {
    use ::image::DynamicImage as D;
    let img = ::image::load_from_memory_with_format(bytes, ::image::ImageFormat::Png).map_err(
        |source| ImageError::Decode {
            what: what.to_owned(),
            source,
        },
    )?;
    let (w, h) = (img.width(), img.height());
    let data: Vec<u16> = match &img {
        D::ImageLuma8(b) => b.as_raw().iter().map(|&p| u16::from(p) * 257).collect(),
        D::ImageLumaA8(b) => b
            .as_raw()
            .chunks_exact(2)
            .map(|p| u16::from(p[0]) * 257)
            .collect(),
        D::ImageLuma16(b) => b.as_raw().clone(),
        D::ImageLumaA16(b) => b.as_raw().chunks_exact(2).map(|p| p[0]).collect(),
        D::ImageRgb8(b) => b
            .as_raw()
            .chunks_exact(3)
            .map(|p| luma(u32::from(p[0]), u32::from(p[1]), u32::from(p[2])) * 257)
            .collect(),
        D::ImageRgba8(b) => b
            .as_raw()
            .chunks_exact(4)
            .map(|p| luma(u32::from(p[0]), u32::from(p[1]), u32::from(p[2])) * 257)
            .collect(),
        D::ImageRgb16(b) => b
            .as_raw()
            .chunks_exact(3)
            .map(|p| luma(u32::from(p[0]), u32::from(p[1]), u32::from(p[2])))
            .collect(),
        D::ImageRgba16(b) => b
            .as_raw()
            .chunks_exact(4)
            .map(|p| luma(u32::from(p[0]), u32::from(p[1]), u32::from(p[2])))
            .collect(),
        other => {
            return Err(ImageError::Format {
                what: what.to_owned(),
                format: format!("{:?}", other.color()),
            });
        }
    };
    GrayImage::from_vec(w, h, data)
}

/// Calls `visit` with the index of each 4-connected neighbour of pixel index `p` in a
/// `w`×`h` row-major image (the flood fills of speckle removal and texture gaps).
#[inline]
pub(crate) fn for_each_neighbour4(p: usize, w: usize, h: usize, mut visit: impl FnMut(usize)) {
    let (x, y) = (p % w, p / w);
    if x > 0 {
        visit(p - 1);
    }
    if x + 1 < w {
        visit(p + 1);
    }
    if y > 0 {
        visit(p - w);
    }
    if y + 1 < h {
        visit(p + w);
    }
}

/// Encodes 8-bit grey, 16-bit grey or 8-bit RGB pixels as PNG bytes.
pub fn encode_png(width: u32, height: u32, pixels: PngPixels<'_>) -> Result<Vec<u8>, ImageError> {
    encode_png_with(width, height, pixels, PngSpeed::Small)
}

/// What a PNG encoding favours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PngSpeed {
    /// The encoder's default compression: files to keep.
    Small,
    /// Fast compression and the `Sub` filter: pictures sent while they are fresh (a
    /// 1800×1070 frame picture in a few milliseconds instead of about 60).
    Fast,
}

/// [`encode_png`] with the compression chosen.
pub fn encode_png_with(
    width: u32,
    height: u32,
    pixels: PngPixels<'_>,
    speed: PngSpeed,
) -> Result<Vec<u8>, ImageError> {
    use ::image::ImageEncoder;
    use ::image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let (bytes, color): (std::borrow::Cow<'_, [u8]>, _) = match pixels {
        PngPixels::Gray8(p) => (p.into(), ::image::ExtendedColorType::L8),
        // The encoder takes 16-bit samples in native byte order.
        PngPixels::Gray16(p) => (
            p.iter()
                .flat_map(|v| v.to_ne_bytes())
                .collect::<Vec<u8>>()
                .into(),
            ::image::ExtendedColorType::L16,
        ),
        PngPixels::Rgb8(p) => (p.into(), ::image::ExtendedColorType::Rgb8),
    };
    let mut out = Vec::new();
    let encoder = match speed {
        PngSpeed::Small => PngEncoder::new(&mut out),
        PngSpeed::Fast => {
            PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        }
    };
    encoder
        .write_image(&bytes, width, height, color)
        .map_err(|e| ImageError::Encode {
            message: e.to_string(),
        })?;
    Ok(out)
}

/// Pixel buffers `encode_png` writes.
#[derive(Debug, Clone, Copy)]
pub enum PngPixels<'a> {
    Gray8(&'a [u8]),
    Gray16(&'a [u16]),
    Rgb8(&'a [u8]),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_16_bit() -> Result<(), ImageError> {
        let px: Vec<u16> = (0..12).map(|i| i * 5000).collect();
        let bytes = encode_png(4, 3, PngPixels::Gray16(&px))?;
        let img = decode_png(&bytes, "test")?;
        assert_eq!((img.width(), img.height()), (4, 3));
        assert_eq!(img.pixels(), &px[..]);
        Ok(())
    }

    #[test]
    fn rgb_becomes_luma() -> Result<(), ImageError> {
        let px = [255u8, 0, 0, 0, 255, 0];
        let img = decode_png(&encode_png(2, 1, PngPixels::Rgb8(&px))?, "rgb")?;
        assert_eq!(img.get(0, 0), 76 * 257);
        assert_eq!(img.get(1, 0), 150 * 257);
        Ok(())
    }

    #[test]
    fn garbage_is_an_error_naming_the_source() {
        let err = decode_png(b"not a png", "left.png").expect_err("must fail");
        assert!(err.to_string().contains("left.png"), "{err}");
    }
}
