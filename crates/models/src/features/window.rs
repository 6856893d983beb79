//! Sliding windows: where the crops go, and how their token grids are blended into one
//! feature map with a Gaussian weight centred on each crop,
//! `F(u) = sum_k G(u - c_k) F_k(u - c_k) / sum_k G(u - c_k)`,
//! where `F_k` is crop `k`'s token grid bilinearly upsampled to pixels.

use rayon::prelude::*;

use lesv_scene::FeatureMap;

/// A crop of the working image, in its pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Crop {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Crop {
    fn centre(&self) -> (f64, f64) {
        (
            self.x as f64 + self.width as f64 / 2.0,
            self.y as f64 + self.height as f64 / 2.0,
        )
    }
}

/// How overlapping crops are weighted where they meet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Weighting {
    /// `exp(-|u - c|^2 / (2 sigma^2))`, sigma in pixels: the method's choice.
    Gaussian { sigma: f64 },
    /// Every crop that covers a pixel counts the same (RADSeg's average; for ablations).
    Uniform,
}

/// Start offsets of crops of `crop` pixels every `stride` pixels along a side of `len`
/// pixels, the last one flush with the end so that every pixel is covered.
pub fn positions(len: usize, crop: usize, stride: usize) -> Vec<usize> {
    let crop = crop.min(len);
    let stride = stride.max(1);
    let count = (len - crop).div_ceil(stride) + 1;
    (0..count).map(|i| (i * stride).min(len - crop)).collect()
}

/// The crops tiling a `width x height` image.
pub fn layout(width: usize, height: usize, crop: [usize; 2], stride: [usize; 2]) -> Vec<Crop> {
    let [crop_h, crop_w] = crop;
    let [stride_h, stride_w] = stride;
    let mut crops = Vec::new();
    for y in positions(height, crop_h, stride_h) {
        for x in positions(width, crop_w, stride_w) {
            crops.push(Crop {
                x,
                y,
                width: crop_w.min(width),
                height: crop_h.min(height),
            });
        }
    }
    crops
}

/// Blends the crops' token grids into a `grid_w x grid_h` map covering the whole
/// `image_w x image_h` working image (cell `(r, c)` centred on pixel
/// `((c + 0.5) W / w, (r + 0.5) H / h)`). Not normalised.
pub fn blend(
    crops: &[(Crop, FeatureMap)],
    image_w: usize,
    image_h: usize,
    grid_w: usize,
    grid_h: usize,
    weighting: Weighting,
) -> FeatureMap {
    let dim = crops.first().map_or(0, |(_, tokens)| tokens.dim);
    // Written zeros, not `vec![0.0; n]`: calloc's pages are the shared zero page until
    // written, and the `+=` below reads first, so every page would take a second
    // (copy-on-write) fault with a TLB flush on every core -- most of the blend's time.
    let mut data = Vec::with_capacity(grid_w * grid_h * dim);
    data.resize(grid_w * grid_h * dim, 0f32);
    data.par_chunks_mut(grid_w * dim)
        .enumerate()
        .for_each(|(row, out_row)| {
            let v = (row as f64 + 0.5) * image_h as f64 / grid_h as f64;
            let mut total = vec![0f64; grid_w];
            for (crop, tokens) in crops {
                let local_v = v - crop.y as f64;
                if local_v < 0.0 || local_v >= crop.height as f64 {
                    continue;
                }
                let (centre_u, centre_v) = crop.centre();
                // Only the columns whose centres can fall inside the crop (the exact test
                // follows); a row meets few of the crops across it.
                let to_col = |x: usize| x as f64 * grid_w as f64 / image_w as f64 - 0.5;
                let first = (to_col(crop.x).floor().max(0.0) as usize).min(grid_w);
                let last =
                    ((to_col(crop.x + crop.width).ceil() + 1.0).max(0.0) as usize).min(grid_w);
                for (col, out) in out_row
                    .chunks_exact_mut(dim)
                    .enumerate()
                    .skip(first)
                    .take(last.saturating_sub(first))
                {
                    let u = (col as f64 + 0.5) * image_w as f64 / grid_w as f64;
                    let local_u = u - crop.x as f64;
                    if local_u < 0.0 || local_u >= crop.width as f64 {
                        continue;
                    }
                    let weight = match weighting {
                        Weighting::Uniform => 1.0,
                        Weighting::Gaussian { sigma } => {
                            let d2 = (u - centre_u).powi(2) + (v - centre_v).powi(2);
                            (-d2 / (2.0 * sigma * sigma)).exp()
                        }
                    };
                    // A cell at a crop's far corner can underflow to 0 weight; keep a floor
                    // so that a pixel covered only there still gets a value.
                    let weight = weight.max(1e-30);
                    total[col] += weight;
                    tokens.add_bilinear(
                        local_u,
                        local_v,
                        crop.width as u32,
                        crop.height as u32,
                        weight as f32,
                        out,
                    );
                }
            }
            for (col, out) in out_row.chunks_exact_mut(dim).enumerate() {
                let scale = if total[col] > 0.0 {
                    (1.0 / total[col]) as f32
                } else {
                    0.0
                };
                out.iter_mut().for_each(|o| *o *= scale);
            }
        });
    FeatureMap {
        width: grid_w,
        height: grid_h,
        dim,
        data,
    }
}

/// `map` resampled to `width x height` (bilinear, cell centres aligned, borders held);
/// `map` itself when it has that size already.
pub fn resample(map: FeatureMap, width: usize, height: usize) -> FeatureMap {
    if map.width == width && map.height == height {
        return map;
    }
    let dim = map.dim;
    let mut data = vec![0f32; width * height * dim];
    data.par_chunks_mut(width * dim)
        .enumerate()
        .for_each(|(row, out_row)| {
            let v = row as f64 + 0.5;
            for (col, out) in out_row.chunks_exact_mut(dim).enumerate() {
                map.sample_bilinear(col as f64 + 0.5, v, width as u32, height as u32, out);
            }
        });
    FeatureMap {
        width,
        height,
        dim,
        data,
    }
}

/// L2-normalises every cell in place (all-zero cells stay zero).
pub fn normalize_cells(map: &mut FeatureMap) {
    let dim = map.dim;
    map.data.par_chunks_mut(dim).for_each(|cell| {
        let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            cell.iter_mut().for_each(|v| *v /= norm);
        }
    });
}

/// Mean L2 distance between horizontally and vertically adjacent cells of a normalised
/// map, split into pairs that straddle a crop border of `crops` (scaled to the map) and
/// the rest: `(across borders, elsewhere)`. The seam measure of the blending tests and
/// benchmark.
pub fn seam_jumps(map: &FeatureMap, crops: &[Crop], image_w: usize, image_h: usize) -> (f64, f64) {
    let (sx, sy) = (
        map.width as f64 / image_w as f64,
        map.height as f64 / image_h as f64,
    );
    // A pair (c, c + 1) straddles a vertical border at pixel x when the border lies
    // between the two cell centres.
    let straddles = |a: f64, b: f64, borders: &[f64]| borders.iter().any(|&e| a < e && e <= b);
    let mut xs: Vec<f64> = Vec::new();
    let mut ys: Vec<f64> = Vec::new();
    for c in crops {
        for e in [c.x, c.x + c.width] {
            if e > 0 && e < image_w {
                xs.push(e as f64 * sx);
            }
        }
        for e in [c.y, c.y + c.height] {
            if e > 0 && e < image_h {
                ys.push(e as f64 * sy);
            }
        }
    }
    let distance = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y) * (x - y))
            .sum::<f32>()
            .sqrt() as f64
    };
    let (mut across, mut n_across, mut rest, mut n_rest) = (0.0, 0usize, 0.0, 0usize);
    for r in 0..map.height {
        for c in 0..map.width {
            let here = map.cell(r, c);
            if c + 1 < map.width {
                let d = distance(here, map.cell(r, c + 1));
                if straddles(c as f64 + 0.5, c as f64 + 1.5, &xs) {
                    (across, n_across) = (across + d, n_across + 1);
                } else {
                    (rest, n_rest) = (rest + d, n_rest + 1);
                }
            }
            if r + 1 < map.height {
                let d = distance(here, map.cell(r + 1, c));
                if straddles(r as f64 + 0.5, r as f64 + 1.5, &ys) {
                    (across, n_across) = (across + d, n_across + 1);
                } else {
                    (rest, n_rest) = (rest + d, n_rest + 1);
                }
            }
        }
    }
    (across / n_across.max(1) as f64, rest / n_rest.max(1) as f64)
}
