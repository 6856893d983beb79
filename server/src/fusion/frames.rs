//! Decoded frames for fusion, kept in memory up to a byte budget so that later batches
//! do not decode them again; frames past the budget are decoded on every use.

use std::sync::Arc;

use crate::scene_io::{DepthMap, FeatureMap, RgbImage, Scene, SceneError};

pub struct FrameData {
    pub depth: DepthMap,
    pub features: FeatureMap,
    pub rgb: RgbImage,
}

impl FrameData {
    fn bytes(&self) -> usize {
        self.depth.data.len() * 4 + self.features.data.len() * 4 + self.rgb.data.len() * 3
    }
}

pub struct FrameStore<'a> {
    scene: &'a Scene,
    cache: Vec<Option<Arc<FrameData>>>,
    budget: usize,
    used: usize,
    dim: Option<usize>,
}

impl<'a> FrameStore<'a> {
    pub fn new(scene: &'a Scene, budget: usize) -> Self {
        FrameStore {
            scene,
            cache: vec![None; scene.frames.len()],
            budget,
            used: 0,
            dim: None,
        }
    }

    pub fn scene(&self) -> &'a Scene {
        self.scene
    }

    /// Feature width, known once the first frame is loaded.
    pub fn feature_dim(&self) -> Option<usize> {
        self.dim
    }

    pub fn get(&mut self, index: usize) -> Result<Arc<FrameData>, SceneError> {
        if let Some(data) = &self.cache[index] {
            return Ok(data.clone());
        }
        let frame = &self.scene.frames[index];
        let depth = frame.load_depth()?;
        let features = frame.load_features(self.dim)?;
        let rgb = frame.load_rgb()?;
        self.dim = Some(features.dim);
        let data = Arc::new(FrameData {
            depth,
            features,
            rgb,
        });
        let bytes = data.bytes();
        if self.used + bytes <= self.budget {
            self.used += bytes;
            self.cache[index] = Some(data.clone());
        }
        Ok(data)
    }
}
