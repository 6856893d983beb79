//! Per-frame rasters: depth, dense features, colour.

use std::io::BufReader;
use std::path::Path;

use super::npy;
use super::transforms::Frame;
use super::{Access, SceneError};

/// z-depth in metres, row-major; invalid pixels are NaN.
#[derive(Clone, Debug)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthMap {
    /// The depth under image pixel `(u, v)` of an image `image_w x image_h` (the map may
    /// have another resolution), nearest sample; NaN when invalid or outside.
    #[inline]
    pub fn at_image_pixel(&self, u: f64, v: f64, image_w: u32, image_h: u32) -> f32 {
        raster_index(u, v, image_w, image_h, self.width, self.height)
            .map_or(f32::NAN, |i| self.data[i])
    }

    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|d| d.is_finite()).count()
    }
}

/// A dense `(h, w, D)` feature map covering the whole image: cell `(r, c)` covers image
/// pixels `[c*W/w, (c+1)*W/w) x [r*H/h, (r+1)*H/h)`.
///
/// Values are f32 unless `T` says otherwise: fusion holds the maps in f16, as they are
/// stored (half the bytes to keep, spill and sample; [`Frame::load_features_f16`]).
#[derive(Clone, Debug)]
pub struct FeatureMap<T = f32> {
    pub width: usize,
    pub height: usize,
    pub dim: usize,
    pub data: Vec<T>,
}

impl<T> FeatureMap<T> {
    pub fn cell(&self, row: usize, col: usize) -> &[T] {
        let at = (row * self.width + col) * self.dim;
        &self.data[at..at + self.dim]
    }

    /// The four bilinear taps of image pixel `(u, v)`: cells `[(y0, x0), (y0, x1),
    /// (y1, x0), (y1, x1)]` and their weights, summing to 1.
    #[inline]
    pub fn bilinear_taps(&self, u: f64, v: f64, image_w: u32, image_h: u32) -> BilinearTaps {
        let fx = (u * self.width as f64 / image_w as f64 - 0.5).clamp(0.0, (self.width - 1) as f64);
        let fy =
            (v * self.height as f64 / image_h as f64 - 0.5).clamp(0.0, (self.height - 1) as f64);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (tx, ty) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
        BilinearTaps {
            cells: [(y0, x0), (y0, x1), (y1, x0), (y1, x1)],
            weights: [
                (1.0 - tx) * (1.0 - ty),
                tx * (1.0 - ty),
                (1.0 - tx) * ty,
                tx * ty,
            ],
        }
    }
}

impl<T: Copy + Into<f32>> FeatureMap<T> {
    /// Bilinear sample at image pixel `(u, v)` (continuous, pixel centres at +0.5) of an
    /// image `image_w x image_h`, into `out`. Cell centres sit at the middle of the pixels
    /// they cover; outside the outermost centres the border cells are held.
    #[inline]
    pub fn sample_bilinear(&self, u: f64, v: f64, image_w: u32, image_h: u32, out: &mut [f32]) {
        out.fill(0.0);
        self.add_bilinear(u, v, image_w, image_h, 1.0, out);
    }

    /// `out += weight * sample_bilinear(u, v, ...)`, in one pass.
    pub fn add_bilinear(
        &self,
        u: f64,
        v: f64,
        image_w: u32,
        image_h: u32,
        weight: f32,
        out: &mut [f32],
    ) {
        self.add_taps(self.bilinear_taps(u, v, image_w, image_h), weight, out);
    }

    /// `out += weight * (the taps' blend of the cells)`, the four cells' slices zipped so
    /// that the loop vectorises.
    #[inline]
    pub fn add_taps(&self, taps: BilinearTaps, weight: f32, out: &mut [f32]) {
        let [w00, w01, w10, w11] = taps.weights.map(|w| w * weight);
        let [a, b, c, d] = taps.cells.map(|(r, col)| self.cell(r, col));
        for ((((o, &a), &b), &c), &d) in out.iter_mut().zip(a).zip(b).zip(c).zip(d) {
            *o += w00 * a.into() + w01 * b.into() + w10 * c.into() + w11 * d.into();
        }
    }
}

/// Four cells of a feature map and their weights (see [`FeatureMap::bilinear_taps`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BilinearTaps {
    /// `(row, col)` of each tap.
    pub cells: [(usize, usize); 4],
    pub weights: [f32; 4],
}

/// 8-bit RGB, row-major.
#[derive(Clone, Debug)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<[u8; 3]>,
}

impl RgbImage {
    #[inline]
    pub fn at_image_pixel(&self, u: f64, v: f64, image_w: u32, image_h: u32) -> Option<[u8; 3]> {
        raster_index(u, v, image_w, image_h, self.width, self.height).map(|i| self.data[i])
    }
}

/// Index of the sample under image pixel `(u, v)` in a `width x height` raster that
/// covers an `image_w x image_h` image (nearest sample); `None` outside.
#[inline]
pub fn raster_index(
    u: f64,
    v: f64,
    image_w: u32,
    image_h: u32,
    width: u32,
    height: u32,
) -> Option<usize> {
    raster_cell(u, v, image_w, image_h, width, height)
        .map(|(x, y)| y as usize * width as usize + x as usize)
}

/// Column and row of [`raster_index`]'s sample (`index = row * width + column`).
#[inline]
pub fn raster_cell(
    u: f64,
    v: f64,
    image_w: u32,
    image_h: u32,
    width: u32,
    height: u32,
) -> Option<(u32, u32)> {
    let x = (u * width as f64 / image_w as f64).floor();
    let y = (v * height as f64 / image_h as f64).floor();
    (x >= 0.0 && y >= 0.0 && x < width as f64 && y < height as f64).then_some((x as u32, y as u32))
}

fn decode_png(path: &Path, access: &Access) -> Result<(png::OutputInfo, Vec<u8>), SceneError> {
    let bad = |reason: String| SceneError::BadFile {
        path: path.into(),
        reason,
    };
    let file = access.open(path)?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| bad(format!("not a readable PNG: {e}")))?;
    // The header's size, checked before a buffer is sized from it.
    let (width, height) = (reader.info().width, reader.info().height);
    access.check_pixels(path, width as u64, height as u64)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("PNG is too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("PNG data unreadable: {e}")))?;
    buf.truncate(info.buffer_size());
    Ok((info, buf))
}

impl Frame {
    /// An `.npy` of this frame through its access rules: the first `image_dims` axes are
    /// pixels, capped like any image's.
    fn read_npy<T: npy::NpyFloat>(
        &self,
        path: &Path,
        image_dims: usize,
    ) -> Result<npy::NpyArray<T>, SceneError> {
        let file = self.access.open(path)?;
        npy::read_float_file(file, path, |shape| {
            let pixels = shape.iter().take(image_dims).product::<usize>() as u64;
            if pixels > self.access.max_pixels() {
                return Err(format!(
                    "shape {shape:?} is {pixels} pixels, more than the {} allowed (jobs.max_image_pixels)",
                    self.access.max_pixels()
                ));
            }
            Ok(())
        })
    }

    /// The frame's depth map in metres. 16-bit PNG: `value * depth_scale`, 0 = invalid.
    /// `.npy`: float metres; 0, negative-zero, NaN and inf mark invalid pixels (the common
    /// sensor conventions); a negative depth is an error.
    pub fn load_depth(&self) -> Result<DepthMap, SceneError> {
        let path = self
            .depth_path
            .as_ref()
            .ok_or_else(|| self.error("has no depth_file_path"))?;
        self.load_map(path, "depth", self.depth_scale as f32)
    }

    /// The frame's monocular depth prior (`mono_depth_file_path`): relative inverse depth
    /// (disparity: larger is nearer) of any scale and shift, as Depth Anything and MiDaS
    /// give it. 16-bit PNG values are taken as they are; 0 and non-finite values mark
    /// pixels without a prediction. `None` when the frame names no prior.
    pub fn load_mono_depth(&self) -> Result<Option<DepthMap>, SceneError> {
        match &self.mono_depth_path {
            Some(path) => self.load_map(path, "monocular depth", 1.0).map(Some),
            None => Ok(None),
        }
    }

    /// A per-pixel map of non-negative values: a 16-bit grayscale PNG (`value * scale`,
    /// 0 = none) or an `(h, w)` float `.npy` (0, NaN and inf = none). `what` names it in
    /// errors.
    fn load_map(&self, path: &Path, what: &str, scale: f32) -> Result<DepthMap, SceneError> {
        let in_frame = |e: SceneError| self.error(e.to_string());
        let ext = super::extension(path);
        let depth = match ext.as_str() {
            "png" => {
                let (info, buf) = decode_png(path, &self.access).map_err(in_frame)?;
                if info.color_type != png::ColorType::Grayscale
                    || info.bit_depth != png::BitDepth::Sixteen
                {
                    return Err(self.error(format!(
                        "{}: {what} PNG must be 16-bit grayscale, found {:?} {:?}",
                        path.display(),
                        info.bit_depth,
                        info.color_type
                    )));
                }
                let data = buf
                    .chunks_exact(2)
                    .map(|b| match u16::from_be_bytes([b[0], b[1]]) {
                        0 => f32::NAN,
                        v => v as f32 * scale,
                    })
                    .collect();
                DepthMap {
                    width: info.width,
                    height: info.height,
                    data,
                }
            }
            "npy" => {
                let array = self.read_npy::<f32>(path, 1).map_err(in_frame)?;
                let (h, w) = match array.shape.as_slice() {
                    [h, w] | [h, w, 1] => (*h, *w),
                    s => {
                        return Err(self.error(format!(
                            "{}: {what} must have shape (h, w), found {s:?}",
                            path.display()
                        )));
                    }
                };
                if let Some(i) = array.data.iter().position(|&d| d < 0.0) {
                    return Err(self.error(format!(
                        "{}: negative {what} {} at pixel {}",
                        path.display(),
                        array.data[i],
                        i
                    )));
                }
                let data = array
                    .data
                    .into_iter()
                    .map(|d| {
                        if d.is_finite() && d > 0.0 {
                            d
                        } else {
                            f32::NAN
                        }
                    })
                    .collect();
                DepthMap {
                    width: w as u32,
                    height: h as u32,
                    data,
                }
            }
            _ => {
                return Err(self.error(format!(
                    "{}: {what} must be a 16-bit .png or a .npy",
                    path.display()
                )));
            }
        };
        if depth.width == 0 || depth.height == 0 {
            return Err(self.error(format!("{}: {what} map is empty", path.display())));
        }
        Ok(depth)
    }

    /// The frame's dense feature map, `(h, w, D)` f16/f32. NaN or infinite values are an
    /// error (a broken feature extractor), as is a width `expected_dim` does not match.
    pub fn load_features(&self, expected_dim: Option<usize>) -> Result<FeatureMap, SceneError> {
        self.load_features_as(expected_dim)
    }

    /// [`load_features`](Self::load_features) kept in f16: an f16 file as it is stored,
    /// wider ones rounded to f16 (a volume's features are f16 anyway).
    pub fn load_features_f16(
        &self,
        expected_dim: Option<usize>,
    ) -> Result<FeatureMap<half::f16>, SceneError> {
        self.load_features_as(expected_dim)
    }

    fn load_features_as<T: npy::NpyFloat + std::fmt::Display>(
        &self,
        expected_dim: Option<usize>,
    ) -> Result<FeatureMap<T>, SceneError> {
        let path = self
            .feature_path
            .as_ref()
            .ok_or_else(|| self.error("has no feature_file_path"))?;
        let array = self
            .read_npy::<T>(path, 2)
            .map_err(|e| self.error(e.to_string()))?;
        let [h, w, dim] = array.shape[..] else {
            return Err(self.error(format!(
                "{}: features must have shape (h, w, D), found {:?}",
                path.display(),
                array.shape
            )));
        };
        if h == 0 || w == 0 || dim == 0 {
            return Err(self.error(format!(
                "{}: features have an empty shape {:?}",
                path.display(),
                array.shape
            )));
        }
        if let Some(expected) = expected_dim
            && dim != expected
        {
            return Err(self.error(format!(
                "{}: features are {dim} wide, but earlier frames are {expected} wide; every frame needs the same D",
                path.display()
            )));
        }
        if let Some(i) = array
            .data
            .iter()
            .position(|v| !npy::NpyFloat::is_finite(*v))
        {
            let (cell, channel) = (i / dim, i % dim);
            return Err(self.error(format!(
                "{}: feature value at row {}, column {}, channel {channel} is {} (NaN/inf); re-extract this frame's features",
                path.display(),
                cell / w,
                cell % w,
                array.data[i]
            )));
        }
        Ok(FeatureMap {
            width: w,
            height: h,
            dim,
            data: array.data,
        })
    }

    /// The frame's colour image (PNG, 8 or 16 bit, grey/RGB/RGBA; or JPEG).
    pub fn load_rgb(&self) -> Result<RgbImage, SceneError> {
        let path = &self.image_path;
        let in_frame = |e: SceneError| self.error(e.to_string());
        let ext = super::extension(path);
        match ext.as_str() {
            "png" => {
                let (info, buf) = decode_png(path, &self.access).map_err(in_frame)?;
                let channels = info.color_type.samples();
                let bytes_per_sample = if info.bit_depth == png::BitDepth::Sixteen {
                    2
                } else {
                    1
                };
                let stride = channels * bytes_per_sample;
                let data = buf
                    .chunks_exact(stride)
                    .map(|px| {
                        let s = |c: usize| px[c.min(channels - 1).min(2) * bytes_per_sample];
                        if channels >= 3 {
                            [s(0), s(1), s(2)]
                        } else {
                            [s(0), s(0), s(0)]
                        }
                    })
                    .collect();
                Ok(RgbImage {
                    width: info.width,
                    height: info.height,
                    data,
                })
            }
            "jpg" | "jpeg" => {
                let file = self.access.open(path).map_err(in_frame)?;
                let mut decoder = jpeg_decoder::Decoder::new(BufReader::new(file));
                decoder.read_info().map_err(|e| {
                    self.error(format!("{}: not a readable JPEG: {e}", path.display()))
                })?;
                if let Some(info) = decoder.info() {
                    self.access
                        .check_pixels(path, info.width as u64, info.height as u64)
                        .map_err(in_frame)?;
                }
                let pixels = decoder.decode().map_err(|e| {
                    self.error(format!("{}: not a readable JPEG: {e}", path.display()))
                })?;
                let info = decoder
                    .info()
                    .ok_or_else(|| self.error(format!("{}: JPEG has no header", path.display())))?;
                let data = match info.pixel_format {
                    jpeg_decoder::PixelFormat::RGB24 => {
                        pixels.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
                    }
                    jpeg_decoder::PixelFormat::L8 => pixels.iter().map(|&g| [g, g, g]).collect(),
                    other => {
                        return Err(self.error(format!(
                            "{}: JPEG pixel format {other:?} is not supported",
                            path.display()
                        )));
                    }
                };
                Ok(RgbImage {
                    width: info.width as u32,
                    height: info.height as u32,
                    data,
                })
            }
            _ => Err(self.error(format!(
                "{}: colour images must be .png or .jpg",
                path.display()
            ))),
        }
    }
}

/// Writes a PNG of `width x height` pixels of `colour` at `depth` bits (`data` as the
/// png crate takes it: rows top first, 16-bit samples big-endian).
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), SceneError> {
    let file = std::fs::File::create(path).map_err(|e| SceneError::io(path, e))?;
    encode_png(
        std::io::BufWriter::new(file),
        width,
        height,
        colour,
        depth,
        data,
    )
    .map_err(|e| SceneError::BadFile {
        path: path.into(),
        reason: e.to_string(),
    })
}

fn encode_png(
    out: impl std::io::Write,
    width: u32,
    height: u32,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<(), png::EncodingError> {
    let mut encoder = png::Encoder::new(out, width, height);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(data)?;
    writer.finish()
}

/// Writes 8-bit RGB pixels (row-major, top first) as a PNG.
pub fn write_rgb_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> Result<(), SceneError> {
    write_png(
        path,
        width,
        height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        rgb,
    )
}

/// 8-bit RGB pixels as PNG bytes (`None` when `rgb` is not `width x height x 3`).
pub fn rgb_png_bytes(width: u32, height: u32, rgb: &[u8]) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    encode_png(
        &mut out,
        width,
        height,
        png::ColorType::Rgb,
        png::BitDepth::Eight,
        rgb,
    )
    .ok()?;
    Some(out)
}
