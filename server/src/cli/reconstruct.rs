//! The reconstruction knobs `lesv fuse` and `lesv jobs submit` share (defaults: README,
//! "Reconstruction"): how frames without depth get it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use lesv_models::depth::DepthTower;
use lesv_radiance::{Photometric, ReconstructOptions, TrainOptions};

#[derive(Args, Clone, Debug, Default)]
pub struct ReconstructArgs {
    /// Training iterations of the radiance field for frames without depth.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Spherical-harmonic degree of its colour, 0 to 3.
    #[arg(long)]
    pub sh_degree: Option<usize>,
    /// Weight of the D-SSIM loss term.
    #[arg(long)]
    pub ssim_weight: Option<f32>,
    /// Weight of the final-transmittance term (scenes closed around the cameras, e.g. rooms).
    #[arg(long)]
    pub inside_weight: Option<f32>,
    /// Weight of the distortion loss (compact weights along each ray).
    #[arg(long)]
    pub distortion_weight: Option<f32>,
    /// Weight of the ascending-density regulariser (surfaces solid behind).
    #[arg(long)]
    pub ascending_weight: Option<f32>,
    /// Photometric loss: mse or l1.
    #[arg(long, value_parser = ["mse", "l1"])]
    pub photometric: Option<String>,
    /// Octree level of the initial grid over the scene's bound.
    #[arg(long)]
    pub init_level: Option<u32>,
    /// Raw density the initial grid starts at (SVRaster: -10, empty).
    #[arg(long, allow_hyphen_values = true)]
    pub density_init: Option<f32>,
    /// Checkpoint the training every this many iterations (0: never).
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Iterations between pruning and subdivision rounds (checkpoints fall on rounds).
    #[arg(long)]
    pub adapt_every: Option<usize>,
    /// Nothing nearer a camera than this many metres is rendered (the near plane).
    #[arg(long)]
    pub near: Option<f32>,
    /// Weight of the monocular depth prior (frames' `mono_depth_file_path`, or
    /// `--depth-model`'s predictions); 0 turns it off.
    #[arg(long)]
    pub depth_prior_weight: Option<f32>,
    /// Weight of the normal prior (the rendered surface's normals against the aligned
    /// monocular depth's); 0 turns it off.
    #[arg(long)]
    pub normal_prior_weight: Option<f32>,
    /// Share of the iterations after which the depth prior joins (0 to 1).
    #[arg(long)]
    pub depth_prior_from: Option<f32>,
    /// Shift the depth prior to each training patch's own medians instead of the whole
    /// view's (SVRaster's whole-image loss).
    #[arg(long)]
    pub depth_prior_patchwise: bool,
    /// Fuse the field's median depth alone. By default a frame with a prior takes its
    /// fusion depth from the prior mapped onto the field's depth (a robust line per
    /// view), wherever the two agree within 25 %.
    #[arg(long)]
    pub no_depth_from_prior: bool,
    /// Evaluation: leave every N-th frame out of training and report the PSNR on them.
    #[arg(long, value_name = "N")]
    pub hold_out_every: Option<usize>,
    /// Render depth from this trained field (export_svraster.py's layout) instead of training.
    #[arg(long, value_name = "DIR")]
    pub svraster: Option<PathBuf>,
}

/// The depth tower in `dir`, if one is named, with the runtime found as for the others.
pub fn load_depth_tower(
    dir: Option<&Path>,
    onnxruntime: Option<&Path>,
) -> Result<Option<DepthTower>> {
    let Some(dir) = dir else { return Ok(None) };
    let runtime = lesv_models::onnx::find_runtime(onnxruntime, dir);
    let tower = DepthTower::load(dir, &runtime)
        .with_context(|| format!("cannot load the depth tower in {}", dir.display()))?;
    tracing::info!(model = %dir.display(), fingerprint = tower.fingerprint(), "depth tower loaded");
    Ok(Some(tower))
}

impl ReconstructArgs {
    /// The options, `None` when every knob is at its default.
    pub fn options(&self) -> Option<ReconstructOptions> {
        let d = ReconstructOptions::default();
        let o = ReconstructOptions {
            train: TrainOptions {
                iterations: self.iterations.unwrap_or(d.train.iterations),
                ssim_weight: self.ssim_weight.unwrap_or(d.train.ssim_weight),
                inside_weight: self.inside_weight.unwrap_or(d.train.inside_weight),
                adapt_every: self.adapt_every.unwrap_or(d.train.adapt_every),
                near: self.near.unwrap_or(d.train.near),
                distortion_weight: self.distortion_weight.unwrap_or(d.train.distortion_weight),
                ascending_weight: self.ascending_weight.unwrap_or(d.train.ascending_weight),
                depth_prior_weight: self
                    .depth_prior_weight
                    .unwrap_or(d.train.depth_prior_weight),
                depth_prior_from: self.depth_prior_from.unwrap_or(d.train.depth_prior_from),
                normal_prior_weight: self
                    .normal_prior_weight
                    .unwrap_or(d.train.normal_prior_weight),
                depth_prior_patchwise: self.depth_prior_patchwise,
                photometric: match self.photometric.as_deref() {
                    Some("l1") => Photometric::L1,
                    _ => Photometric::Mse,
                },
                ..d.train.clone()
            },
            sh_degree: self.sh_degree.unwrap_or(d.sh_degree),
            init_level: self.init_level.unwrap_or(d.init_level),
            density_init: self.density_init.unwrap_or(d.density_init),
            checkpoint_every: self.checkpoint_every.unwrap_or(d.checkpoint_every),
            hold_out_every: self.hold_out_every.unwrap_or(d.hold_out_every),
            depth_from_prior: !self.no_depth_from_prior,
            ..d.clone()
        };
        (o != d).then_some(o)
    }

    /// The request form.
    pub fn to_pb(&self) -> Option<lesv_proto::v1::ReconstructionOptions> {
        self.options()
            .map(|o| lesv_service::api::pb_reconstruction(&o))
    }
}
