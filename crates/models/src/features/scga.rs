//! SCGA, self-correlating global aggregation (RADSeg): every token is replaced by an
//! average of the tokens it resembles, over the whole image. With `x_i` the tokens and
//! `s_ij = cos(x_i, x_j)`: `a_ij = scale * (s_ij - mean(s))`, pairs with `a_ij < 0` masked
//! out, `x'_i = sum_j softmax_j(a_ij) x_j`. It evens out the windows' disagreements that
//! sliding-window inference leaves, so it runs only when more than one window was used.

use ndarray::{Array2, ArrayView2, Axis, s};
use rayon::prelude::*;

/// Rows of the similarity matrix held at once (a block is `BLOCK x N` floats).
const BLOCK: usize = 256;

/// SCGA over `tokens` (`n x dim`, row-major), returning the aggregated tokens.
/// `mean(s)` over all pairs is `|sum_i u_i|^2 / n^2` for unit `u_i`, so the matrix is never
/// held whole: memory is `BLOCK x n` per thread.
pub fn aggregate(tokens: &[f32], n: usize, dim: usize, scale: f32) -> Vec<f32> {
    assert_eq!(tokens.len(), n * dim);
    if n == 0 {
        return Vec::new();
    }
    let x = ArrayView2::from_shape((n, dim), tokens).expect("n x dim tokens");
    let mut unit = x.to_owned();
    for mut row in unit.rows_mut() {
        let norm = row.dot(&row).sqrt();
        if norm > 0.0 {
            row /= norm;
        }
    }
    let sum = unit.sum_axis(Axis(0));
    let mean = (sum.dot(&sum) as f64 / (n as f64 * n as f64)) as f32;
    let mut out = vec![0f32; n * dim];
    out.par_chunks_mut(BLOCK * dim)
        .enumerate()
        .for_each(|(block, out_block)| {
            let start = block * BLOCK;
            let rows = out_block.len() / dim;
            let mut sim: Array2<f32> = unit.slice(s![start..start + rows, ..]).dot(&unit.t());
            for (i, mut row) in sim.rows_mut().into_iter().enumerate() {
                let row = row.as_slice_mut().expect("standard layout");
                // scale > 0, so the largest scaled term comes from the largest similarity;
                // the diagonal (cos 1) is never below the mean, so every row keeps a term.
                let max = (row.iter().copied().fold(f32::MIN, f32::max) - mean) * scale;
                let max = max.max(0.0);
                let mut total = 0f32;
                for o in row.iter_mut() {
                    let a = (*o - mean) * scale;
                    *o = if a < 0.0 { 0.0 } else { (a - max).exp() };
                    total += *o;
                }
                if total > 0.0 {
                    let inverse = 1.0 / total;
                    row.iter_mut().for_each(|o| *o *= inverse);
                } else {
                    // A zero token has no direction: it keeps itself.
                    row.fill(0.0);
                    row[start + i] = 1.0;
                }
            }
            let aggregated = sim.dot(&x);
            out_block.copy_from_slice(aggregated.as_slice().expect("standard layout"));
        });
    out
}
