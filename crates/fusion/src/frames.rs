//! Decoded frames for fusion. Up to a byte budget they stay in memory; past it they are
//! written once, decoded, to a scratch file and read back from it on every later use.
//! Fusion visits every frame many times (once per pass and per tile), so decoding
//! again would cost far more than a read, and the file's pages live in the kernel's page
//! cache rather than in this process: peak memory stays at the budget whatever the
//! scene's size.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::sync::Arc;

use half::f16;
use lesv_geometry::median_depth;
use lesv_scene::{DepthMap, FeatureMap, RgbImage, Scene, SceneError};
use rayon::prelude::*;

use crate::taps::CellDepths;

pub struct FrameData {
    pub depth: DepthMap,
    /// In f16, as feature maps are stored: half the bytes of f32 to cache, spill and
    /// sample (the fusion step reads four cells of it per sample).
    pub features: FeatureMap<f16>,
    pub rgb: RgbImage,
    /// Each feature cell's depth range, for edge-aware taps.
    pub cells: CellDepths,
    /// Valid depth pixels in the view (a depth-scale fit needs a share of them).
    pub valid_pixels: usize,
}

impl FrameData {
    pub fn new(depth: DepthMap, features: FeatureMap<f16>, rgb: RgbImage) -> FrameData {
        let cells = CellDepths::new(&depth, features.width, features.height);
        FrameData {
            valid_pixels: lesv_geometry::valid_pixels(&depth),
            depth,
            features,
            rgb,
            cells,
        }
    }

    pub(crate) fn bytes(&self) -> usize {
        size_of_val(self.depth.data.as_slice())
            + size_of_val(self.features.data.as_slice())
            + size_of_val(self.rgb.data.as_slice())
    }
}

/// An append-only scratch file, created on first use in `dir` (the system's temporary
/// directory when `None`) and removed when dropped. Its pages live in the kernel's page
/// cache, not in this process.
pub struct Scratch {
    file: Option<File>,
    end: u64,
    dir: Option<std::path::PathBuf>,
}

impl Scratch {
    pub fn new(dir: Option<&Path>) -> Scratch {
        Scratch {
            file: None,
            end: 0,
            dir: dir.map(Path::to_path_buf),
        }
    }

    /// Failures name the directory (the file itself has no name).
    fn error(&self, e: std::io::Error) -> SceneError {
        let dir = self.dir.clone().unwrap_or_else(std::env::temp_dir);
        SceneError::io(&dir.join("(fusion scratch file)"), e)
    }

    /// Appends `parts` one after another; returns where the first starts.
    pub fn append(&mut self, parts: &[&[u8]]) -> Result<u64, SceneError> {
        if self.file.is_none() {
            let file = match &self.dir {
                Some(dir) => tempfile::tempfile_in(dir),
                None => tempfile::tempfile(),
            }
            .map_err(|e| self.error(e))?;
            self.file = Some(file);
        }
        let file = self.file.as_ref().expect("created above");
        let (start, mut at) = (self.end, self.end);
        for part in parts {
            file.write_all_at(part, at).map_err(|e| self.error(e))?;
            at += part.len() as u64;
        }
        self.end = at;
        Ok(start)
    }

    /// Fills `out` from `offset` (written before by [`append`](Self::append)).
    pub fn read(&self, offset: u64, out: &mut [u8]) -> Result<(), SceneError> {
        let file = self.file.as_ref().expect("read after append");
        file.read_exact_at(out, offset).map_err(|e| self.error(e))
    }

    /// Forgets everything written (the file is reused from its start).
    pub fn clear(&mut self) {
        self.end = 0;
    }
}

/// Where a spilled frame lies in the scratch file, and its shapes. The layout is depth,
/// the cells' depth ranges, features, colour: depth first, so that the passes that need
/// only depth ([`FrameStore::depth`]) read only its bytes, and the ranges are stored
/// rather than found again on every read.
#[derive(Clone, Copy)]
struct Spilled {
    offset: u64,
    depth: (u32, u32),
    features: (usize, usize, usize),
    rgb: (u32, u32),
    valid_pixels: usize,
}

impl Spilled {
    fn depth_bytes(&self) -> u64 {
        u64::from(self.depth.0) * u64::from(self.depth.1) * 4
    }

    fn cells(&self) -> usize {
        self.features.0 * self.features.1
    }
}

/// A frame's depth map: borrowed from a frame in memory, or read on its own from the
/// scratch file.
pub enum Depth {
    Cached(Arc<FrameData>),
    Read {
        depth: DepthMap,
        valid_pixels: usize,
        feature_width: usize,
    },
}

impl Depth {
    /// The frame's valid depth pixels ([`FrameData::valid_pixels`]).
    pub fn valid_pixels(&self) -> usize {
        match self {
            Depth::Cached(frame) => frame.valid_pixels,
            Depth::Read { valid_pixels, .. } => *valid_pixels,
        }
    }

    /// Columns of the frame's feature map.
    pub fn feature_width(&self) -> usize {
        match self {
            Depth::Cached(frame) => frame.features.width,
            Depth::Read { feature_width, .. } => *feature_width,
        }
    }
}

impl std::ops::Deref for Depth {
    type Target = DepthMap;

    fn deref(&self) -> &DepthMap {
        match self {
            Depth::Cached(frame) => &frame.depth,
            Depth::Read { depth, .. } => depth,
        }
    }
}

pub struct FrameStore<'a> {
    scene: &'a Scene,
    cache: Vec<Option<Arc<FrameData>>>,
    spilled: Vec<Option<Spilled>>,
    spill: Scratch,
    budget: usize,
    used: usize,
    dim: Option<usize>,
    /// Each frame's [`median_depth`] once found (`Some(None)`: no finite depth).
    medians: Vec<Option<Option<f64>>>,
    /// Buffers of spilled frames read back and handed in again ([`recycle`](Self::recycle)),
    /// for the next reads to fill.
    spare: Vec<FrameData>,
}

/// Read-back frames whose buffers [`FrameStore::recycle`] keeps: a group of frames being
/// fused, and the next one's first.
const SPARE_FRAMES: usize = 6;

/// Decodes one frame (its features checked against `dim` once known).
fn load(frame: &lesv_scene::Frame, dim: Option<usize>) -> Result<FrameData, SceneError> {
    let depth = frame.load_depth()?;
    let features = frame.load_features_f16(dim)?;
    let rgb = frame.load_rgb()?;
    Ok(FrameData::new(depth, features, rgb))
}

impl<'a> FrameStore<'a> {
    /// `scratch_dir`: where the spill file goes (`None`: the system's temporary dir).
    pub fn new(scene: &'a Scene, budget: usize, scratch_dir: Option<&Path>) -> Self {
        FrameStore {
            scene,
            cache: vec![None; scene.frames.len()],
            spilled: vec![None; scene.frames.len()],
            spill: Scratch::new(scratch_dir),
            budget,
            used: 0,
            dim: None,
            medians: vec![None; scene.frames.len()],
            spare: Vec::new(),
        }
    }

    /// Takes back a frame [`get`](Self::get) gave: when it was read back from the scratch
    /// file and nothing else holds it, its buffers are kept for the next frames read back.
    /// Fusing reads every spilled frame again for each batch of voxels that it sees, and
    /// buffers made afresh each time came from pages that the kernel faulted in and
    /// cleared (at ScanNet's size, 7.4 MB of features a frame, a fifth of the job's CPU).
    pub fn recycle(&mut self, data: Arc<FrameData>) {
        if self.spare.len() < SPARE_FRAMES
            && let Ok(data) = Arc::try_unwrap(data)
        {
            self.spare.push(data);
        }
    }

    /// Lets go of the buffers [`recycle`](Self::recycle) kept (where a tile's fusing ends,
    /// so that they do not stay resident through the next tile's geometry).
    pub fn release_spare(&mut self) {
        self.spare.clear();
    }

    pub fn scene(&self) -> &'a Scene {
        self.scene
    }

    /// Feature width, known once the first frame is loaded.
    pub fn feature_dim(&self) -> Option<usize> {
        self.dim
    }

    /// Bytes of frames kept in memory.
    #[cfg(test)]
    pub fn cached_bytes(&self) -> usize {
        self.used
    }

    /// The median depths of the frames of `views` (index, depth map): those not known
    /// yet found at once, a frame per thread (a median is a selection over every pixel,
    /// which one thread doing view after view made a tenth of the room's marking), then
    /// remembered (every tile's TSDF marking asks for them).
    pub fn median_depths(&mut self, views: &[(usize, &DepthMap)]) -> Vec<Option<f64>> {
        let known = &self.medians;
        let found: Vec<Option<Option<f64>>> = views
            .par_iter()
            .map(|&(k, depth)| known[k].is_none().then(|| median_depth(depth)))
            .collect();
        for (&(k, _), median) in views.iter().zip(found) {
            if median.is_some() {
                self.medians[k] = median;
            }
        }
        views
            .iter()
            .map(|&(k, _)| self.medians[k].expect("found above"))
            .collect()
    }

    /// Frame `index`'s depth map alone: the passes over depth (extent, octree, TSDF, the
    /// mesh-depth confidence) read a spilled frame's depth bytes and nothing else.
    pub fn depth(&mut self, index: usize) -> Result<Depth, SceneError> {
        if self.cache[index].is_none()
            && let Some(at) = self.spilled[index]
        {
            let mut data = vec![0f32; (at.depth.0 * at.depth.1) as usize];
            self.spill
                .read(at.offset, bytemuck::cast_slice_mut(&mut data))?;
            return Ok(Depth::Read {
                depth: DepthMap {
                    width: at.depth.0,
                    height: at.depth.1,
                    data,
                },
                valid_pixels: at.valid_pixels,
                feature_width: at.features.0,
            });
        }
        self.get(index).map(Depth::Cached)
    }

    pub fn get(&mut self, index: usize) -> Result<Arc<FrameData>, SceneError> {
        if let Some(data) = &self.cache[index] {
            return Ok(data.clone());
        }
        if let Some(at) = self.spilled[index] {
            return self.read_spilled(at).map(Arc::new);
        }
        let data = load(&self.scene.frames[index], self.dim)?;
        self.keep(index, data)
    }

    /// Decodes the frames of `indices` not yet loaded, several at once (rayon), and keeps
    /// each as [`get`](Self::get) would, in index order: what is cached and what spills
    /// is the same as loading them one by one, and so is the error (the first failing
    /// frame's). The first pass over the scene calls this a few frames ahead, so that
    /// decoding (PNG, `.npy`) uses every core.
    pub fn load_ahead(&mut self, indices: std::ops::Range<usize>) -> Result<(), SceneError> {
        let mut todo: Vec<usize> = indices
            .filter(|&k| self.cache[k].is_none() && self.spilled[k].is_none())
            .collect();
        if self.dim.is_none()
            && let Some(first) = todo.first().copied()
        {
            // The first frame fixes D, which every other frame is checked against.
            self.get(first)?;
            todo.remove(0);
        }
        let frames = &self.scene.frames;
        let dim = self.dim;
        let loaded: Vec<Result<FrameData, SceneError>> =
            todo.par_iter().map(|&k| load(&frames[k], dim)).collect();
        for (k, data) in todo.into_iter().zip(loaded) {
            self.keep(k, data?)?;
        }
        Ok(())
    }

    /// Keeps frame `index`'s decoded data: in memory within the budget, else spilled.
    fn keep(&mut self, index: usize, data: FrameData) -> Result<Arc<FrameData>, SceneError> {
        self.dim = Some(data.features.dim);
        let data = Arc::new(data);
        let bytes = data.bytes();
        if self.used + bytes <= self.budget {
            self.used += bytes;
            self.cache[index] = Some(data.clone());
        } else {
            self.write_spilled(index, &data)?;
        }
        Ok(data)
    }

    fn write_spilled(&mut self, index: usize, data: &FrameData) -> Result<(), SceneError> {
        let offset = self.spill.append(&[
            bytemuck::cast_slice(&data.depth.data),
            bytemuck::cast_slice(&data.cells.ranges),
            bytemuck::cast_slice(&data.features.data),
            bytemuck::cast_slice(&data.rgb.data),
        ])?;
        self.spilled[index] = Some(Spilled {
            offset,
            depth: (data.depth.width, data.depth.height),
            features: (data.features.width, data.features.height, data.features.dim),
            rgb: (data.rgb.width, data.rgb.height),
            valid_pixels: data.valid_pixels,
        });
        Ok(())
    }

    fn read_spilled(&mut self, at: Spilled) -> Result<FrameData, SceneError> {
        // A recycled frame's buffers, every byte overwritten below: sized anew only where
        // the shapes differ.
        let (mut depth, mut ranges, mut features, mut rgb) = match self.spare.pop() {
            Some(frame) => (
                frame.depth.data,
                frame.cells.ranges,
                frame.features.data,
                frame.rgb.data,
            ),
            None => Default::default(),
        };
        depth.resize((at.depth.0 * at.depth.1) as usize, 0.0);
        ranges.resize(at.cells(), [0.0; 2]);
        features.resize(at.features.0 * at.features.1 * at.features.2, f16::ZERO);
        rgb.resize((at.rgb.0 * at.rgb.1) as usize, [0; 3]);
        let read = |offset: u64, bytes: &mut [u8]| self.spill.read(offset, bytes);
        let mut offset = at.offset;
        read(offset, bytemuck::cast_slice_mut(&mut depth))?;
        offset += at.depth_bytes();
        read(offset, bytemuck::cast_slice_mut(&mut ranges))?;
        offset += size_of_val(ranges.as_slice()) as u64;
        read(offset, bytemuck::cast_slice_mut(&mut features))?;
        offset += size_of_val(features.as_slice()) as u64;
        read(offset, bytemuck::cast_slice_mut(&mut rgb))?;
        Ok(FrameData {
            valid_pixels: at.valid_pixels,
            depth: DepthMap {
                width: at.depth.0,
                height: at.depth.1,
                data: depth,
            },
            cells: CellDepths {
                width: at.features.0,
                height: at.features.1,
                ranges,
            },
            features: FeatureMap {
                width: at.features.0,
                height: at.features.1,
                dim: at.features.2,
                data: features,
            },
            rgb: RgbImage {
                width: at.rgb.0,
                height: at.rgb.1,
                data: rgb,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic scene of `frames` frames in a fresh directory.
    fn scene_of(frames: usize) -> (tempfile::TempDir, Scene) {
        let dir = tempfile::tempdir().unwrap();
        let options = lesv_synthetic::SyntheticOptions {
            frames,
            ..Default::default()
        };
        lesv_synthetic::generate(dir.path(), &options).unwrap();
        let scene = lesv_scene::read_scene(dir.path()).unwrap();
        (dir, scene)
    }

    #[test]
    fn frames_past_the_budget_come_back_from_the_scratch_file_unchanged() {
        let (dir, scene) = scene_of(4);
        let mut all = FrameStore::new(&scene, usize::MAX, None);
        // Room for one frame: the other three spill.
        let one = all.get(0).unwrap().bytes();
        let mut tight = FrameStore::new(&scene, one, Some(dir.path()));
        for round in 0..2 {
            for k in 0..4 {
                let (a, b) = (all.get(k).unwrap(), tight.get(k).unwrap());
                assert_eq!(a.depth.data.len(), b.depth.data.len());
                assert!(
                    a.depth
                        .data
                        .iter()
                        .zip(&b.depth.data)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "round {round} frame {k}: depth"
                );
                assert_eq!(a.features.data, b.features.data, "round {round} frame {k}");
                assert_eq!(a.cells.ranges, b.cells.ranges, "the stored cell ranges");
                let depth = tight.depth(k).unwrap();
                assert!(matches!(depth, Depth::Read { .. }) == (k != 0));
                assert_eq!(
                    (depth.valid_pixels(), depth.feature_width()),
                    (a.valid_pixels, a.features.width),
                    "frame {k}: what the depth read alone says of the frame"
                );
                assert!(
                    a.depth
                        .data
                        .iter()
                        .zip(&depth.data)
                        .all(|(x, y)| x.to_bits() == y.to_bits())
                        && (depth.width, depth.height) == (a.depth.width, a.depth.height),
                    "frame {k}: depth read alone"
                );
                assert_eq!(
                    (a.features.width, a.features.dim),
                    (b.features.width, b.features.dim)
                );
                assert_eq!(a.rgb.data, b.rgb.data);
                // In the second round, frames read back go through recycled buffers: the
                // next frame read fills them whole (a stale byte would fail above).
                if round == 1 {
                    drop(depth);
                    let before = tight.spare.len();
                    tight.recycle(b);
                    assert_eq!(tight.spare.len(), before + usize::from(k != 0), "frame {k}");
                }
            }
        }
        assert!(!tight.spare.is_empty());
        tight.release_spare();
        assert!(tight.spare.is_empty());
        assert_eq!(tight.cached_bytes(), one);
        assert_eq!(tight.spilled.iter().flatten().count(), 3);
    }

    #[test]
    fn frames_loaded_ahead_are_kept_as_one_by_one_and_fail_at_the_first_bad_frame() {
        let (dir, scene) = scene_of(5);
        let mut one_by_one = FrameStore::new(&scene, usize::MAX, None);
        let two = 2 * one_by_one.get(0).unwrap().bytes();
        let mut ahead = FrameStore::new(&scene, two, Some(dir.path()));
        ahead.load_ahead(0..3).unwrap();
        ahead.load_ahead(3..5).unwrap();
        // The same split as loading in order: the first two in memory, the rest spilled.
        assert_eq!(
            ahead.cache.iter().map(Option::is_some).collect::<Vec<_>>(),
            [true, true, false, false, false]
        );
        assert_eq!(ahead.spilled.iter().flatten().count(), 3);
        for k in 0..5 {
            let (a, b) = (one_by_one.get(k).unwrap(), ahead.get(k).unwrap());
            assert_eq!(a.features.data, b.features.data, "frame {k}");
            assert_eq!(a.cells.ranges, b.cells.ranges, "frame {k}");
            assert_eq!(a.rgb.data, b.rgb.data, "frame {k}");
        }
        // Frames 2 and 4 lose their depth: the error names frame 2's file.
        let depth_of = |k: usize| scene.frames[k].depth_path.clone().unwrap();
        for k in [2, 4] {
            std::fs::remove_file(depth_of(k)).unwrap();
        }
        let mut broken = FrameStore::new(&scene, usize::MAX, None);
        let err = broken.load_ahead(0..5).unwrap_err().to_string();
        let name = depth_of(2)
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        assert!(err.contains(&name), "{err}");
    }

    #[test]
    fn median_depths_are_each_views_own_found_once() {
        let (_dir, scene) = scene_of(3);
        let mut store = FrameStore::new(&scene, usize::MAX, None);
        let depths: Vec<Depth> = (0..3).map(|k| store.depth(k).unwrap()).collect();
        let want: Vec<Option<f64>> = depths.iter().map(|d| median_depth(d)).collect();
        assert!(want.iter().all(Option::is_some));
        assert!(
            want[0] != want[1] || want[1] != want[2],
            "views of one depth"
        );
        // Asked in another order, with a repeat: each frame's own median.
        let order = [2, 0, 2, 1];
        let views: Vec<(usize, &DepthMap)> = order.iter().map(|&k| (k, &*depths[k])).collect();
        let medians = store.median_depths(&views);
        assert_eq!(medians, order.map(|k| want[k]).to_vec());
        // Remembered: asked again with a map of no finite depth, frame 1 keeps its median.
        let empty = DepthMap {
            width: 2,
            height: 1,
            data: vec![f32::NAN; 2],
        };
        assert_eq!(store.median_depths(&[(1, &empty)]), vec![want[1]]);
        let (_dir, scene) = scene_of(1);
        let mut fresh = FrameStore::new(&scene, usize::MAX, None);
        assert_eq!(fresh.median_depths(&[(0, &empty)]), vec![None]);
    }
}
