//! Where a fusion run is: the [`Stage`] enum progress consumers match on, the
//! [`Progress`] reports, and the clock that turns them into `stage_seconds`.

use std::time::Instant;

/// The stages of a fusion job, in the order they first run (the tile stages repeat per
/// tile). Progress consumers match on this, so a new or renamed stage is a compile error
/// wherever it is not handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Image-only frames through the image tower (jobs and `lesv extract`), before fusion.
    ExtractingFeatures,
    /// Frames without depth: a radiance field trained on the colours (issue 17), whose
    /// rendered depth fusion then takes; `done` of `total` counts iterations.
    Reconstructing,
    ReadingFrames,
    PlanningOctree,
    AllocatingVoxels,
    TsdfWeights,
    TsdfMarking,
    TsdfIntegrating,
    Meshing,
    RenderingMeshDepth,
    Fusing,
    Publishing,
}

impl Stage {
    /// What progress lines, job records and `stage_seconds` call it.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::ExtractingFeatures => "extracting features",
            Stage::Reconstructing => "reconstructing",
            Stage::ReadingFrames => "reading frames",
            Stage::PlanningOctree => "planning octree",
            Stage::AllocatingVoxels => "allocating voxels",
            Stage::TsdfWeights => "tsdf: weights",
            Stage::TsdfMarking => "tsdf: marking",
            Stage::TsdfIntegrating => "tsdf: integrating",
            Stage::Meshing => "meshing",
            Stage::RenderingMeshDepth => "rendering mesh depth",
            Stage::Fusing => "fusing",
            Stage::Publishing => "publishing",
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where fusion is, for progress displays.
#[derive(Clone, Debug)]
pub struct Progress {
    pub stage: Stage,
    pub done: u64,
    pub total: u64,
    /// Voxels allocated so far (0 until the allocation pass ends).
    pub voxels: u64,
    /// The spatial tile being built, of `tiles` (0 of 1 outside the tile stages; the
    /// tile stages' `done` and `total` count within the tile).
    pub tile: u64,
    pub tiles: u64,
    /// How training goes, in [`Stage::Reconstructing`].
    pub training: Option<Training>,
}

/// The loss and PSNR of a reconstruction's latest iteration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Training {
    pub loss: f32,
    /// dB, on the iteration's rays.
    pub psnr: f32,
}

impl Progress {
    /// What a progress line says: the stage, and in reconstruction the loss and PSNR.
    pub fn describe(&self) -> String {
        match self.training {
            Some(t) => format!(
                "{} (iteration {} of {}, loss {:.4}, PSNR {:.1} dB)",
                self.stage, self.done, self.total, t.loss, t.psnr
            ),
            None => self.stage.name().to_string(),
        }
    }
}

/// Wall time per progress stage: a stage lasts from its first report to the next stage's,
/// summed over its runs (one per tile).
pub(crate) struct StageClock {
    /// Finished stages with their seconds, and the running one with its start.
    state: std::sync::Mutex<StageTimes>,
}

type StageTimes = (Vec<(String, f64)>, Option<(Stage, Instant)>);

impl StageClock {
    pub(crate) fn new() -> StageClock {
        StageClock {
            state: std::sync::Mutex::new((Vec::new(), None)),
        }
    }

    pub(crate) fn observe(&self, stage: Stage) {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let (done, current) = &mut *state;
        match current {
            Some((name, _)) if *name == stage => {}
            _ => {
                if let Some((name, since)) = current.take() {
                    add_stage(done, name.name(), since.elapsed().as_secs_f64());
                }
                *current = Some((stage, Instant::now()));
            }
        }
    }

    pub(crate) fn finish(&self) -> Vec<(String, f64)> {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let (done, current) = &mut *state;
        if let Some((name, since)) = current.take() {
            add_stage(done, name.name(), since.elapsed().as_secs_f64());
        }
        std::mem::take(done)
    }
}

/// Stages run again for every tile: their times add up under one name.
fn add_stage(done: &mut Vec<(String, f64)>, name: &str, seconds: f64) {
    tracing::debug!(stage = name, seconds, "stage done");
    match done.iter_mut().find(|(n, _)| n == name) {
        Some((_, total)) => *total += seconds,
        None => done.push((name.to_string(), seconds)),
    }
}

/// Where a tile stands among all, for progress.
#[derive(Clone, Copy)]
pub(crate) struct TileAt {
    pub index: usize,
    pub count: usize,
    pub voxels: u64,
}

impl TileAt {
    /// A report of `stage` at `done` of `total` within this tile.
    pub fn progress(self, stage: Stage, done: u64, total: u64) -> Progress {
        Progress {
            stage,
            done,
            total,
            voxels: self.voxels,
            tile: self.index as u64,
            tiles: self.count as u64,
            training: None,
        }
    }
}
