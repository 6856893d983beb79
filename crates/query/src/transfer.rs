//! Point transfer: each point takes its K nearest voxel centres (a k-d tree built once
//! per scene on load), weights them `exp(-d^2 / (2 sigma^2))`, averages their features,
//! and picks the label whose embedding has the highest cosine with that mean. `d` is the
//! distance from the point to the voxel's cube, not its centre (0 inside it): a coarse
//! voxel of an octree stands for all of its cube, so a point on a far wall that a coarse
//! voxel covers is on it, not 4 fine voxels away from its centre. A point with no voxel
//! within reach takes its nearest voxel's label (unless the caller set a hard reach),
//! and every point's distance to its nearest voxel comes back with the labels.

use std::num::NonZero;

use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use rayon::prelude::*;

use super::QueryError;
use lesv_volume::{Volume, VoxelKey};

/// Most neighbours a request may ask for.
pub const MAX_K: usize = 64;

/// A memory-mapped volume plus the spatial index over its voxel centres.
pub struct SceneIndex {
    volume: Volume,
    tree: ImmutableKdTree<f32, u32, 3, 32>,
    /// Global index of each shard's first voxel, plus the total at the end.
    shard_starts: Vec<usize>,
    finest_voxel_size: f64,
    /// The edge fusion was asked for (the manifest's base level): the scale of defaults.
    base_voxel_size: f64,
    bounds: [[f32; 3]; 2],
    /// Each voxel's surface normal, computed on the first transfer ([`Self::normals`]).
    normals: std::sync::OnceLock<Vec<[f32; 3]>>,
    /// Where this scene's scans run (the CPU unless the catalog chose a device).
    scan: Box<dyn crate::ScanBackend>,
}

/// `C x D` label embeddings, each row L2-normalised on construction.
#[derive(Clone, Debug)]
pub struct LabelMatrix {
    count: usize,
    dim: usize,
    rows: Vec<f32>,
}

impl LabelMatrix {
    pub fn new(count: usize, dim: usize, mut rows: Vec<f32>) -> Result<Self, QueryError> {
        if count == 0 || dim == 0 {
            return Err(QueryError::InvalidArgument(
                "the label set is empty: give at least one label embedding".into(),
            ));
        }
        if rows.len() != count * dim {
            return Err(QueryError::InvalidArgument(format!(
                "label embeddings hold {} floats, but {count} labels x {dim} dims need {}",
                rows.len(),
                count * dim
            )));
        }
        for (c, row) in rows.chunks_exact_mut(dim).enumerate() {
            if row.iter().any(|v| !v.is_finite()) {
                return Err(QueryError::InvalidArgument(format!(
                    "label embedding {c} holds NaN or infinite values"
                )));
            }
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm < 1e-12 {
                return Err(QueryError::InvalidArgument(format!(
                    "label embedding {c} is all zeros"
                )));
            }
            row.iter_mut().for_each(|v| *v /= norm);
        }
        Ok(LabelMatrix { count, dim, rows })
    }

    pub fn count(&self) -> usize {
        self.count
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
}

#[derive(Clone, Copy, Debug)]
pub struct TransferParams {
    pub k: usize,
    /// Gaussian scale of the neighbour weights, metres.
    pub sigma: f64,
    /// Neighbours farther than this are ignored.
    pub max_distance: f64,
    /// A point with no voxel within `max_distance` takes its nearest voxel's label
    /// (`false`: -1). On unless the request set `max_distance` itself: a caller who asks
    /// for a reach gets it as a hard limit.
    pub nearest_beyond_reach: bool,
    /// Surface-aware weights: each neighbour's weight is also multiplied by
    /// `exp(-h^2 / (2 plane_sigma^2))`, `h` the point's distance from the neighbour's
    /// tangent plane (its normal from the voxel centres around it), so that a point takes
    /// the surface it lies on rather than one meeting it at an edge. `None`: off, the
    /// default of every request: on the held-out tuning scenes it cost 0.08 to 0.13 mIoU
    /// (README, "Fusion accuracy"); the K-blend's averaging is worth more than the edge.
    pub plane_sigma: Option<f64>,
}

#[derive(Clone, Debug, Default)]
pub struct TransferResult {
    /// Row of the label matrix per point, -1 when no voxel is within reach (and
    /// `nearest_beyond_reach` is off).
    pub labels: Vec<i32>,
    /// Distance from each point to its nearest voxel's cube, metres (0 inside a voxel).
    pub distances: Vec<f32>,
    /// Cosine of each point's feature with its label (NaN when unlabelled).
    pub scores: Vec<f32>,
    /// `N x D` interpolated features (normalised), when asked for.
    pub features: Option<Vec<f32>>,
}

impl SceneIndex {
    pub fn build(volume: Volume) -> SceneIndex {
        let root = volume.root_cube();
        let mut centres = Vec::with_capacity(volume.voxel_count());
        let mut shard_starts = Vec::with_capacity(volume.shards().len() + 1);
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        let mut finest_level = 0;
        for shard in volume.shards() {
            shard_starts.push(centres.len());
            for &raw in shard.keys() {
                let key = VoxelKey::decode(raw).expect("keys verified on open");
                finest_level = finest_level.max(key.level);
                let c = root.centre_f32(key).to_array();
                for a in 0..3 {
                    lo[a] = lo[a].min(c[a]);
                    hi[a] = hi[a].max(c[a]);
                }
                centres.push(c);
            }
        }
        shard_starts.push(centres.len());
        let tree = ImmutableKdTree::new_from_slice(&centres);
        let finest_voxel_size = root.voxel_size(finest_level);
        let base_voxel_size = root.voxel_size(volume.manifest().base_level().min(finest_level));
        SceneIndex {
            volume,
            tree,
            shard_starts,
            finest_voxel_size,
            base_voxel_size,
            bounds: [lo, hi],
            normals: std::sync::OnceLock::new(),
            scan: Box::new(crate::CpuScan),
        }
    }

    /// Scans of this scene run on `backend` (made from this volume's rows) from now on.
    pub fn set_scan_backend(&mut self, backend: Box<dyn crate::ScanBackend>) {
        self.scan = backend;
    }

    pub fn scan_backend(&self) -> &dyn crate::ScanBackend {
        self.scan.as_ref()
    }

    /// DATA_LOSS when a shard's file shrank under its mapping while this scene was read:
    /// what was read past the end was zeros, not the scene.
    pub fn check_mapping(&self) -> Result<(), QueryError> {
        if self.volume.faulted() {
            return Err(QueryError::DataLoss(format!(
                "scene {:?}: a shard file shrank on disk while it was being read; the scene is being checked again (lesv verify)",
                self.volume.scene_id()
            )));
        }
        Ok(())
    }

    pub fn volume(&self) -> &Volume {
        &self.volume
    }

    pub fn finest_voxel_size(&self) -> f64 {
        self.finest_voxel_size
    }

    /// The voxel size the volume was fused at; voxels split finer where the scene is
    /// sharp make [`Self::finest_voxel_size`] smaller than this.
    pub fn base_voxel_size(&self) -> f64 {
        self.base_voxel_size
    }

    /// Min and max voxel centre.
    pub fn bounds(&self) -> [[f32; 3]; 2] {
        self.bounds
    }

    /// The key of voxel `global` (its index in volume order).
    pub fn key(&self, global: usize) -> VoxelKey {
        let (shard, local) = self.locate(global);
        let raw = self.volume.shards()[shard].keys()[local];
        VoxelKey::decode(raw).expect("keys verified on open")
    }

    /// Which shard holds voxel `global`, and its index there.
    fn locate(&self, global: usize) -> (usize, usize) {
        let shard = self.shard_starts.partition_point(|&s| s <= global) - 1;
        (shard, global - self.shard_starts[shard])
    }

    /// Voxel `global`'s feature as f32.
    pub fn feature(&self, global: usize) -> Vec<f32> {
        let (shard, local) = self.locate(global);
        self.volume.shards()[shard].feature(local)
    }

    /// Squared distance from `p` to voxel `global`'s cube (0 inside it).
    fn cube_distance_sq(&self, global: usize, p: &[f32; 3]) -> f64 {
        let root = self.volume.root_cube();
        let key = self.key(global);
        let centre = root.centre_f32(key).to_array();
        let half = root.voxel_size(key.level) / 2.0;
        (0..3)
            .map(|a| ((p[a] - centre[a]).abs() as f64 - half).max(0.0).powi(2))
            .sum()
    }

    /// Each voxel's unit normal: the direction in which its [`NORMAL_NEIGHBOURS`] nearest
    /// centres spread least (the plane they lie on); zero where they do not span a plane.
    fn normals(&self) -> &[[f32; 3]] {
        self.normals.get_or_init(|| {
            let k = NonZero::new(NORMAL_NEIGHBOURS.min(self.volume.voxel_count()).max(1)).unwrap();
            let root = self.volume.root_cube();
            (0..self.volume.voxel_count())
                .into_par_iter()
                .map(|v| {
                    let c = root.centre_f32(self.key(v)).to_array();
                    let near: Vec<[f32; 3]> = self
                        .tree
                        .nearest_n::<SquaredEuclidean>(&c, k)
                        .iter()
                        .map(|nn| root.centre_f32(self.key(nn.item as usize)).to_array())
                        .collect();
                    plane_normal(&near)
                })
                .collect()
        })
    }

    /// `acc += weight * feature(global)`.
    fn add_feature(&self, global: usize, weight: f32, acc: &mut [f32]) {
        let (shard, local) = self.locate(global);
        self.volume.shards()[shard]
            .features()
            .add_scaled(local, weight, acc);
    }

    /// Defaults for a request's zero fields: K = 8, sigma = the fused voxel size,
    /// reach = 4 sigma with the nearest voxel's label beyond it. Checks the rest.
    pub fn params(
        &self,
        k: u32,
        sigma: f32,
        max_distance: f32,
    ) -> Result<TransferParams, QueryError> {
        let k = if k == 0 { 8 } else { k as usize };
        if k > MAX_K {
            return Err(QueryError::InvalidArgument(format!(
                "k = {k} neighbours is more than the maximum of {MAX_K}"
            )));
        }
        let sigma = if sigma == 0.0 {
            self.base_voxel_size
        } else {
            sigma as f64
        };
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(QueryError::InvalidArgument(format!(
                "sigma {sigma} must be a positive number of metres"
            )));
        }
        let nearest_beyond_reach = max_distance == 0.0;
        let max_distance = if nearest_beyond_reach {
            4.0 * sigma
        } else {
            max_distance as f64
        };
        if !(max_distance.is_finite() && max_distance > 0.0) {
            return Err(QueryError::InvalidArgument(format!(
                "max_distance {max_distance} must be a positive number of metres"
            )));
        }
        Ok(TransferParams {
            k,
            sigma,
            max_distance,
            nearest_beyond_reach,
            plane_sigma: None,
        })
    }

    /// Each voxel's best label (its row of `labels`), in volume order: the label whose
    /// embedding has the highest cosine with the voxel's feature. A block of voxels at
    /// a time, so no voxels x labels array is ever held; the budget is checked between
    /// blocks.
    pub fn voxel_labels(
        &self,
        labels: &LabelMatrix,
        budget: &super::Budget,
    ) -> Result<Vec<i32>, QueryError> {
        self.check_label_width(labels)?;
        let isa = crate::kernel::Isa::detect();
        let parts = self.volume.feature_rows();
        let chunks = crate::backend::chunks(&parts);
        let mut out = vec![-1i32; self.volume.voxel_count()];
        let mut rest = out.as_mut_slice();
        let mut work = Vec::with_capacity(chunks.len());
        for chunk in &chunks {
            let (part, tail) = rest.split_at_mut(chunk.rows.len());
            work.push((chunk, part));
            rest = tail;
        }
        // 1 MiB of cosines at a time.
        let per_block = ((1 << 18) / labels.count()).max(1);
        work.into_par_iter()
            .try_for_each_init(Vec::new, |scratch, (chunk, out)| {
                let mut start = 0;
                while start < chunk.rows.len() {
                    budget.check()?;
                    let n = per_block.min(chunk.rows.len() - start);
                    scratch.resize(n * labels.count(), 0.0);
                    crate::kernel::dot_rows(isa, chunk.rows.slice(start, n), &labels.rows, scratch);
                    for (v, cosines) in scratch.chunks_exact(labels.count()).enumerate() {
                        let best = cosines
                            .iter()
                            .enumerate()
                            .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)));
                        out[start + v] = best.map_or(-1, |(c, _)| c as i32);
                    }
                    start += n;
                }
                Ok::<_, QueryError>(())
            })?;
        self.check_mapping()?;
        Ok(out)
    }

    fn check_label_width(&self, labels: &LabelMatrix) -> Result<(), QueryError> {
        let dim = self.volume.feature_dim();
        if labels.dim() != dim {
            return Err(QueryError::InvalidArgument(format!(
                "label embeddings are {} wide but scene {} has {dim}-dimensional features",
                labels.dim(),
                self.volume.scene_id()
            )));
        }
        Ok(())
    }

    /// For each point, the voxel whose centre is nearest (global index, volume order):
    /// how a stored mesh's vertices take their voxels' colours, scores and labels.
    pub fn nearest_voxels(&self, points: &[[f32; 3]]) -> Vec<usize> {
        points
            .par_iter()
            .map(|p| self.tree.nearest_one::<SquaredEuclidean>(p).item as usize)
            .collect()
    }

    pub fn transfer(
        &self,
        points: &[[f32; 3]],
        labels: &LabelMatrix,
        params: TransferParams,
        want_features: bool,
        budget: &super::Budget,
    ) -> Result<TransferResult, QueryError> {
        self.check_label_width(labels)?;
        let dim = self.volume.feature_dim();
        if points.is_empty() {
            return Err(QueryError::InvalidArgument(
                "the point chunk is empty: send at least one xyz triple".into(),
            ));
        }
        if let Some(i) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(QueryError::InvalidArgument(format!(
                "point {i} is not finite: {:?}",
                points[i]
            )));
        }
        let k = NonZero::new(params.k.min(self.volume.voxel_count()).max(1)).unwrap();
        let inv_two_sigma_sq = 1.0 / (2.0 * params.sigma * params.sigma);
        let reach_sq = params.max_distance * params.max_distance;
        let normals = params.plane_sigma.map(|_| self.normals());
        let inv_two_plane_sq = params.plane_sigma.map_or(0.0, |s| 1.0 / (2.0 * s * s));
        let root = self.volume.root_cube();
        let n = points.len();
        let mut labels_out = vec![-1i32; n];
        let mut scores_out = vec![f32::NAN; n];
        let mut distances_out = vec![f32::NAN; n];
        // Features only when asked: N x D floats is the largest thing a transfer can hold.
        let mut features_out = want_features.then(|| vec![f32::NAN; n * dim]);
        const BLOCK: usize = 256;
        let feature_blocks: Vec<Option<&mut [f32]>> = match features_out.as_mut() {
            Some(f) => f.chunks_mut(BLOCK * dim).map(Some).collect(),
            None => (0..n.div_ceil(BLOCK)).map(|_| None).collect(),
        };
        let work: Vec<_> = points
            .chunks(BLOCK)
            .zip(labels_out.chunks_mut(BLOCK))
            .zip(scores_out.chunks_mut(BLOCK))
            .zip(distances_out.chunks_mut(BLOCK))
            .zip(feature_blocks)
            .collect();
        // Blocks of 256 points: the budget is checked between them, so a long chunk stops
        // soon after its deadline or its caller.
        work.into_par_iter().try_for_each_init(
            || vec![0f32; dim],
            |mean, ((((block, labels_block), scores_block), distances_block), mut features_block)| {
                budget.check()?;
                for (i, p) in block.iter().enumerate() {
                    mean.fill(0.0);
                    let mut total = 0f64;
                    let mut nearest: Option<(f64, usize)> = None;
                    if self.volume.voxel_count() > 0 {
                        for nn in self.tree.nearest_n::<SquaredEuclidean>(p, k) {
                            let voxel = nn.item as usize;
                            let d2 = self.cube_distance_sq(voxel, p);
                            if nearest.is_none_or(|(best, _)| d2 < best) {
                                nearest = Some((d2, voxel));
                            }
                            if d2 > reach_sq {
                                continue;
                            }
                            let mut w = (-d2 * inv_two_sigma_sq).exp();
                            if let Some(normals) = normals {
                                let nv = normals[voxel];
                                let c = root.centre_f32(self.key(voxel)).to_array();
                                let off: f32 = (0..3).map(|a| nv[a] * (p[a] - c[a])).sum();
                                w *= (-(off as f64).powi(2) * inv_two_plane_sq).exp();
                            }
                            total += w;
                            self.add_feature(voxel, w as f32, mean);
                        }
                    }
                    if let Some((d2, voxel)) = nearest {
                        distances_block[i] = d2.sqrt() as f32;
                        if total <= 0.0 && params.nearest_beyond_reach {
                            self.add_feature(voxel, 1.0, mean);
                            total = 1.0;
                        }
                    }
                    let norm = mean.iter().map(|v| v * v).sum::<f32>().sqrt();
                    if total <= 0.0 || norm < 1e-12 {
                        continue; // unlabelled: -1, NaN
                    }
                    mean.iter_mut().for_each(|v| *v /= norm);
                    let (mut best, mut best_score) = (0usize, f32::NEG_INFINITY);
                    for (c, row) in labels.rows.chunks_exact(dim).enumerate() {
                        let score: f32 = row.iter().zip(mean.iter()).map(|(a, b)| a * b).sum();
                        if score > best_score {
                            (best, best_score) = (c, score);
                        }
                    }
                    labels_block[i] = best as i32;
                    scores_block[i] = best_score;
                    if let Some(f) = features_block.as_deref_mut() {
                        f[i * dim..(i + 1) * dim].copy_from_slice(mean);
                    }
                }
                Ok::<_, QueryError>(())
            },
        )?;
        self.check_mapping()?;
        Ok(TransferResult {
            labels: labels_out,
            scores: scores_out,
            distances: distances_out,
            features: features_out,
        })
    }
}

/// Neighbours whose centres fix a voxel's normal.
const NORMAL_NEIGHBOURS: usize = 12;

/// The unit normal of the plane `points` lie closest to: the covariance's eigenvector of
/// least eigenvalue, by power iteration on `trace - C` (a 3 x 3 needs no solver crate);
/// zero when the points are too few or do not lie on a plane more than a line.
fn plane_normal(points: &[[f32; 3]]) -> [f32; 3] {
    if points.len() < 3 {
        return [0.0; 3];
    }
    let n = points.len() as f64;
    let mut mean = [0f64; 3];
    for p in points {
        (0..3).for_each(|a| mean[a] += p[a] as f64 / n);
    }
    let mut cov = [[0f64; 3]; 3];
    for p in points {
        let d = [
            p[0] as f64 - mean[0],
            p[1] as f64 - mean[1],
            p[2] as f64 - mean[2],
        ];
        for a in 0..3 {
            for b in 0..3 {
                cov[a][b] += d[a] * d[b] / n;
            }
        }
    }
    let trace = cov[0][0] + cov[1][1] + cov[2][2];
    if trace <= 0.0 {
        return [0.0; 3];
    }
    let mut v = [0.577f64, 0.577, 0.577];
    let mut eigen = 0.0;
    for _ in 0..32 {
        let mut next = [0f64; 3];
        for a in 0..3 {
            next[a] = trace * v[a] - (0..3).map(|b| cov[a][b] * v[b]).sum::<f64>();
        }
        let len = next.iter().map(|x| x * x).sum::<f64>().sqrt();
        if len == 0.0 {
            return [0.0; 3];
        }
        eigen = len;
        v = next.map(|x| x / len);
    }
    // A plane: the least spread (trace - eigen) well below the middle one, and the
    // middle one not negligible (points along a line). The middle comes from the other
    // two's sum and product (the sum of the principal 2 x 2 minors is the eigenvalues'
    // pairwise products).
    let least = trace - eigen;
    let minors = cov[0][0] * cov[1][1] - cov[0][1] * cov[1][0] + cov[0][0] * cov[2][2]
        - cov[0][2] * cov[2][0]
        + cov[1][1] * cov[2][2]
        - cov[1][2] * cov[2][1];
    let (sum, product) = (trace - least, minors - least * (trace - least));
    let middle = (sum - (sum * sum - 4.0 * product).max(0.0).sqrt()) / 2.0;
    if middle < 4.0 * least || middle < 0.05 * sum {
        return [0.0; 3];
    }
    v.map(|x| x as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lesv_volume::{Volume, write_random_volume};

    fn index(voxels: usize) -> (tempfile::TempDir, SceneIndex) {
        let dir = tempfile::tempdir().unwrap();
        write_random_volume(dir.path(), "v", voxels, 4, 1_000, 3).unwrap();
        let index = SceneIndex::build(Volume::open(&dir.path().join("v")).unwrap());
        (dir, index)
    }

    #[test]
    fn a_point_on_a_voxel_centre_with_k1_gets_that_voxels_feature() {
        let (_dir, index) = index(2_500);
        let shard = &index.volume().shards()[2];
        let key = VoxelKey::decode(shard.keys()[7]).unwrap();
        let centre = index.volume().root_cube().centre_f32(key).to_array();
        let feature = shard.feature(7);
        let mut rows = vec![0.0; 8];
        rows[4..].copy_from_slice(&feature);
        rows[0] = 1.0; // label 0: unrelated axis
        let labels = LabelMatrix::new(2, 4, rows).unwrap();
        let params = index.params(1, 0.0, 0.0).unwrap();
        let out = index
            .transfer(
                &[centre],
                &labels,
                params,
                true,
                &crate::Budget::unlimited(),
            )
            .unwrap();
        assert_eq!(out.labels, vec![1]);
        assert!((out.scores[0] - 1.0).abs() < 1e-3);
        let got = out.features.unwrap();
        assert!(got.iter().zip(&feature).all(|(a, b)| (a - b).abs() < 2e-3));
    }

    #[test]
    fn a_point_out_of_reach_takes_its_nearest_voxel_unless_the_reach_was_set() {
        let (_dir, index) = index(500);
        let labels = LabelMatrix::new(2, 4, vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]).unwrap();
        // 500 m off one side of the 1 km volume (f32 keeps distances exact to cm there).
        let far = [1500f32, 500.0, 500.0];
        let run = |index: &SceneIndex, params| {
            index
                .transfer(&[far], &labels, params, false, &crate::Budget::unlimited())
                .unwrap()
        };
        // By default: the nearest voxel's label, scored, and how far it is.
        let nearest = run(&index, index.params(0, 0.0, 0.0).unwrap());
        // The voxel whose cube is nearest (all 500 are one size: near the centre-nearest).
        let voxel = (0..500)
            .min_by(|&a, &b| {
                index
                    .cube_distance_sq(a, &far)
                    .total_cmp(&index.cube_distance_sq(b, &far))
            })
            .unwrap();
        let feature = index.feature(voxel);
        let best = if feature[0] >= feature[1] { 0 } else { 1 };
        assert_eq!(nearest.labels, vec![best]);
        assert!(nearest.scores[0].is_finite());
        let centre = index
            .volume()
            .root_cube()
            .centre_f32(index.key(voxel))
            .to_array();
        let to_centre = (0..3)
            .map(|a| (far[a] - centre[a]).powi(2))
            .sum::<f32>()
            .sqrt();
        assert!(
            nearest.distances[0] > 400.0 && nearest.distances[0] < to_centre,
            "{:?} vs {to_centre}",
            nearest.distances
        );
        // A reach the caller set is a hard limit.
        let limited = run(&index, index.params(0, 0.0, 1.0).unwrap());
        assert_eq!(limited.labels, vec![-1]);
        assert!(limited.scores[0].is_nan());
        assert_eq!(limited.distances, nearest.distances);

        let (_dir, empty) = self::index(0);
        assert_eq!(empty.volume().voxel_count(), 0);
        let out = run(&empty, empty.params(0, 0.0, 0.0).unwrap());
        assert_eq!(out.labels, vec![-1]);
        assert!(out.distances[0].is_nan());
    }

    #[test]
    fn distances_are_to_a_voxels_cube_so_a_coarse_voxel_covers_its_corners() {
        let (_dir, index) = index(2_000);
        let voxel = 123;
        let key = index.key(voxel);
        let root = index.volume().root_cube();
        let half = root.voxel_size(key.level) as f32 / 2.0;
        let centre = root.centre_f32(key).to_array();
        let corner = centre.map(|c| c + half * 0.98);
        assert_eq!(
            index.cube_distance_sq(voxel, &corner),
            0.0,
            "inside its cube"
        );
        let outside = [centre[0] + half + 0.25, centre[1], centre[2]];
        let d = index.cube_distance_sq(voxel, &outside).sqrt();
        assert!((d - 0.25).abs() < 1e-4, "{d}");
        // A point by a corner of the cube, far from its centre, is as near as the cube.
        let beside = [
            centre[0] + half + 0.01,
            centre[1] + half * 0.9,
            centre[2] - half * 0.9,
        ];
        let d = index.cube_distance_sq(voxel, &beside).sqrt();
        assert!((d - 0.01).abs() < 1e-4, "{d}");
    }

    #[test]
    fn plane_normals_are_the_least_spread_and_zero_off_a_plane() {
        let mut plane = Vec::new();
        for i in 0..5 {
            for j in 0..5 {
                let (x, y) = (i as f32 * 0.1, j as f32 * 0.1);
                plane.push([x, y, 0.3 * x + 0.002 * ((i * 7 + j * 3) % 5) as f32]);
            }
        }
        let n = plane_normal(&plane);
        let want = [-0.3f32, 0.0, 1.0].map(|v| v / 1.09f32.sqrt());
        let cos: f32 = (0..3).map(|a| n[a] * want[a]).sum();
        assert!(cos.abs() > 0.995, "{n:?}");
        let line: Vec<[f32; 3]> = (0..10).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        assert_eq!(plane_normal(&line), [0.0; 3]);
        let blob: Vec<[f32; 3]> = (0..27)
            .map(|i| [(i % 3) as f32, ((i / 3) % 3) as f32, (i / 9) as f32])
            .collect();
        assert_eq!(
            plane_normal(&blob),
            [0.0; 3],
            "a cube of points has no plane"
        );
        assert_eq!(plane_normal(&plane[..2]), [0.0; 3]);
    }

    #[test]
    fn surface_aware_weights_favour_the_surface_a_point_lies_on_at_an_edge() {
        // A floor (feature e0) meeting a wall (feature e1) along an edge: points on the
        // wall just above the floor.
        let dir = tempfile::tempdir().unwrap();
        let level = 6;
        let mut keys = Vec::new();
        for i in 0..16u32 {
            for j in 0..16u32 {
                keys.push((VoxelKey::new(level, i, j, 0).unwrap().encode(), 0)); // floor
                if i > 0 {
                    keys.push((VoxelKey::new(level, 0, j, i).unwrap().encode(), 1)); // wall
                }
            }
        }
        keys.sort_unstable();
        let dim = 4;
        let mut feature = vec![half::f16::ZERO; keys.len() * dim];
        for (v, (_, surface)) in keys.iter().enumerate() {
            feature[v * dim + surface] = half::f16::ONE;
        }
        let root = lesv_volume::RootCube {
            origin: Default::default(),
            root_size: 1.0,
        };
        let raw: Vec<u64> = keys.iter().map(|k| k.0).collect();
        let mut writer = lesv_volume::VolumeWriter::create(
            dir.path(),
            lesv_volume::VolumeSpec {
                scene_id: "edge".into(),
                feature_dim: dim,
                feature_encoding: lesv_volume::FeatureEncoding::F16,
                embedding_space: "test".into(),
                root,
                provenance: Default::default(),
                radiance_sh_degree: None,
                base_level: None,
            },
            false,
        )
        .unwrap();
        writer
            .write_shard(&lesv_volume::ShardColumns {
                keys: &raw,
                geometry: &vec![0.0; raw.len()],
                colour: &vec![[0; 4]; raw.len()],
                feature: lesv_volume::FeatureRows::f16(dim, &feature).unwrap(),
                weight: &vec![1.0; raw.len()],
                radiance: None,
            })
            .unwrap();
        writer.finish().unwrap();
        let index = SceneIndex::build(Volume::open(&dir.path().join("edge")).unwrap());
        let s = root.voxel_size(level) as f32;
        let labels = LabelMatrix::new(2, dim, vec![1., 0., 0., 0., 0., 1., 0., 0.]).unwrap();
        let points: Vec<[f32; 3]> = (0..8)
            .map(|t| {
                [
                    0.5 * s,
                    (8.0 + 0.1 * t as f32) * s,
                    (1.3 + 0.1 * t as f32) * s,
                ]
            })
            .collect();
        let margins = |plane_sigma: Option<f64>| -> Vec<f32> {
            let params = TransferParams {
                plane_sigma,
                ..index.params(0, 0.0, 0.0).unwrap()
            };
            let out = index
                .transfer(&points, &labels, params, true, &crate::Budget::unlimited())
                .unwrap();
            let f = out.features.unwrap();
            f.chunks_exact(dim).map(|row| row[1] - row[0]).collect()
        };
        let (blend, aware) = (margins(None), margins(Some(s as f64 * 0.5)));
        eprintln!("wall margins without planes {blend:?}, with {aware:?}");
        // By the edge the floor's voxels, off the point's plane, count less: the nearest
        // point turns from the floor to the wall. Higher up the floor is out of reach anyway.
        assert!(blend[0] < 0.0 && aware[0] > 0.05, "{blend:?} vs {aware:?}");
        for (t, (b, a)) in blend.iter().zip(&aware).enumerate() {
            assert!(*a > 0.0);
            if t < 3 {
                assert!(
                    *a > *b + 0.05,
                    "point {t}: wall margin {a} with planes vs {b} without"
                );
            } else {
                assert!(*a > *b - 0.01, "point {t}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn every_voxel_takes_the_label_nearest_its_feature() {
        let (_dir, index) = index(3_000);
        // Three random unit labels; the best of each voxel computed here in f64.
        let rows: Vec<f32> = (0..12)
            .map(|i| ((i * 7919 % 23) as f32 - 11.0) / 11.0)
            .collect();
        let labels = LabelMatrix::new(3, 4, rows).unwrap();
        let got = index
            .voxel_labels(&labels, &crate::Budget::unlimited())
            .unwrap();
        assert_eq!(got.len(), 3_000);
        let mut ties = 0;
        for (v, &label) in got.iter().enumerate() {
            let feature = index.feature(v);
            let cos: Vec<f64> = labels
                .rows
                .chunks_exact(4)
                .map(|r| r.iter().zip(&feature).map(|(a, b)| (a * b) as f64).sum())
                .collect();
            let best = (0..3).max_by(|&a, &b| cos[a].total_cmp(&cos[b])).unwrap();
            if label != best as i32 {
                // Only a near tie may go either way (f16 features).
                assert!((cos[best] - cos[label as usize]).abs() < 1e-3, "voxel {v}");
                ties += 1;
            }
        }
        assert!(ties < 30, "{ties} ties");
        let wide = LabelMatrix::new(1, 5, vec![1.0; 5]).unwrap();
        assert!(
            index
                .voxel_labels(&wide, &crate::Budget::unlimited())
                .is_err()
        );
    }

    #[test]
    fn label_matrices_are_checked() {
        assert!(LabelMatrix::new(0, 4, vec![]).is_err());
        assert!(LabelMatrix::new(2, 2, vec![1.0; 3]).is_err());
        assert!(
            LabelMatrix::new(1, 2, vec![0.0, 0.0])
                .unwrap_err()
                .to_string()
                .contains("all zeros")
        );
        assert!(
            LabelMatrix::new(1, 2, vec![f32::NAN, 1.0])
                .unwrap_err()
                .to_string()
                .contains("NaN")
        );
    }
}
