//! Processing at reduced resolution: the images binned `n` × `n` before stereo (ROS
//! `CameraInfo`'s binning), every stage run on the binned images with the binned camera
//! ([`crate::camera::CameraModel::binned`]), and the per-pixel answers brought back to the
//! camera's resolution, so that a frame's output reads the same with or without it.
//!
//! Matching costs scale with pixels × disparities: 2 × 2 binning divides the stereo stage's
//! work by about eight and every later per-pixel stage's by four. What it costs: a binned
//! pixel of disparity is two full ones, so depth is half as fine at every range (the floor
//! band and the smallest obstacle seen at a given distance grow accordingly), and objects
//! narrower than two pixels are lost. `docs/BENCHMARKS.md` has the figures.
//!
//! Upsampling is by block (nearest neighbour): each full-resolution pixel takes its block's
//! disparity (× `n`), label and class; boxes in pixels cover their blocks, pixel counts are
//! × `n`².

use crate::checks::Warning;
use crate::floor::{PixelClass, TextureGap};
use crate::segment::Cluster;
use crate::stereo::DisparityImage;

/// Largest binning accepted: 4 × 4 leaves a 640 × 480 camera 160 × 120 pixels, about the
/// least the 9 × 7 census and a 16-disparity search still make sense on.
pub const MAX_BINNING: u32 = 4;

/// The full-resolution copies of one frame's per-pixel answers (buffers kept from frame to
/// frame).
#[derive(Debug)]
pub(crate) struct FullResolution {
    pub binning: u32,
    pub width: usize,
    pub height: usize,
    pub disparity: DisparityImage,
    pub labels: Vec<u16>,
    pub classes: Vec<PixelClass>,
    pub clusters: Vec<Cluster>,
    pub gaps: Vec<TextureGap>,
}

impl FullResolution {
    pub fn new(binning: u32, width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self {
            binning,
            width: width as usize,
            height: height as usize,
            disparity: DisparityImage::new_invalid(width, height),
            labels: vec![0; n],
            classes: vec![PixelClass::NoData; n],
            clusters: Vec::new(),
            gaps: Vec::new(),
        }
    }

    /// Brings the frame's answers to full resolution: the disparity, labels and classes
    /// (when the frame has them), clusters and gaps; scales the warnings' boxes in place.
    pub fn take(
        &mut self,
        disparity: &DisparityImage,
        labels: &[u16],
        classes: Option<&[PixelClass]>,
        clusters: &[Cluster],
        gaps: &[TextureGap],
        warnings: &mut [Warning],
    ) {
        disparity.upsample_into(self.binning, &mut self.disparity);
        let (n, bw) = (self.binning as usize, disparity.width() as usize);
        let no_label = crate::segment::label::NO_DISPARITY;
        upsample_by_blocks(labels, bw, n, no_label, &mut self.labels, self.width, |l| l);
        if let Some(classes) = classes {
            let (none, out) = (PixelClass::NoData, &mut self.classes);
            upsample_by_blocks(classes, bw, n, none, out, self.width, |c| c);
        }
        let (binning, width, height) = (self.binning, self.width, self.height);
        let bbox = |b| full_bbox(b, binning, width, height);
        self.clusters.clear();
        self.clusters.extend(clusters.iter().map(|k| Cluster {
            pixels: k.pixels * binning * binning,
            bbox_px: bbox(k.bbox_px),
            disparity_range: k.disparity_range.map(|d| d * binning as f32),
            ..k.clone()
        }));
        self.gaps.clear();
        self.gaps.extend(gaps.iter().map(|g| TextureGap {
            bbox_px: bbox(g.bbox_px),
            ..g.clone()
        }));
        for w in warnings.iter_mut() {
            w.bbox_px = w.bbox_px.map(bbox);
        }
    }
}

/// The full-resolution box (`width` × `height` image) of the blocks of the binned box
/// `[u0, v0, u1, v1]` (inclusive).
fn full_bbox([u0, v0, u1, v1]: [u32; 4], n: u32, width: usize, height: usize) -> [u32; 4] {
    let last = |c: u32, side: usize| (c * n + n - 1).min(side.saturating_sub(1) as u32);
    [u0 * n, v0 * n, last(u1, width), last(v1, height)]
}

/// `src` (rows of `src_width`) upsampled by blocks of `n` into `dst` (rows of `dst_width`),
/// each value through `map`; pixels beyond the last whole block get `fill`. Rows of one
/// block are written once and copied.
pub(crate) fn upsample_by_blocks<T: Copy>(
    src: &[T],
    src_width: usize,
    n: usize,
    fill: T,
    dst: &mut [T],
    dst_width: usize,
    map: impl Fn(T) -> T,
) {
    if src_width == 0 || dst_width == 0 {
        dst.fill(fill);
        return;
    }
    let src_rows = src.len() / src_width;
    for (by, block) in dst.chunks_mut(n * dst_width).enumerate() {
        let (first, rest) = block.split_at_mut(dst_width.min(block.len()));
        if by >= src_rows {
            first.fill(fill);
        } else {
            let line = &src[by * src_width..(by + 1) * src_width];
            let whole = (line.len() * n).min(dst_width);
            for (o, &value) in first[..whole].chunks_mut(n).zip(line) {
                o.fill(map(value));
            }
            first[whole..].fill(fill);
        }
        for row in rest.chunks_exact_mut(dst_width) {
            row.copy_from_slice(first);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_cover_their_full_resolution_pixels() {
        // A 5 × 3 binned image (2 × 2) on an 11 × 7 camera: the last column and row fill no
        // block.
        let src: Vec<u16> = (0..15).collect();
        let mut dst = vec![0u16; 11 * 7];
        upsample_by_blocks(&src, 5, 2, 99, &mut dst, 11, |v| v);
        assert_eq!(&dst[..11], &[0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 99]);
        assert_eq!(&dst[11..22], &dst[..11]);
        assert_eq!(&dst[22..33], &[5, 5, 6, 6, 7, 7, 8, 8, 9, 9, 99]);
        assert!(dst[66..].iter().all(|&p| p == 99), "{:?}", &dst[66..]);
        assert_eq!(full_bbox([1, 0, 4, 2], 2, 11, 7), [2, 0, 9, 5]);
        // Clipped to the image.
        assert_eq!(full_bbox([0, 0, 5, 3], 2, 11, 7), [0, 0, 10, 6]);
    }

    #[test]
    fn disparity_is_scaled_to_full_resolution_pixels() {
        let binned =
            DisparityImage::from_vec(2, 1, vec![3.25, crate::stereo::INVALID_DISPARITY]).unwrap();
        let mut full = DisparityImage::new_invalid(5, 2);
        binned.upsample_into(2, &mut full);
        assert_eq!(
            full.values(),
            &[6.5, 6.5, -1.0, -1.0, -1.0, 6.5, 6.5, -1.0, -1.0, -1.0]
        );
    }
}
