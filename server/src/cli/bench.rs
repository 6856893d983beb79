//! `lesv bench`: the benchmark of README "Performance" (see `lesv_server::bench`).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use lesv_gpu::ComputeDevice;
use lesv_server::bench::{self, BenchOptions};

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Small sizes, every part (under a minute): what CI runs so the benchmark keeps working.
    #[arg(long)]
    quick: bool,
    /// Print the report as JSON instead of tables.
    #[arg(long)]
    json: bool,
    /// Where the GPU columns run: auto (a real GPU when present), cpu (none), or gpu (any
    /// adapter, lavapipe included: correct, but its times say nothing about GPU speed).
    #[arg(long, default_value = "auto")]
    device: ComputeDevice,
    /// Scan sizes as VOXELSxD, comma-separated (default 1Mx64,4Mx64,1Mx256,4Mx256,1Mx1152,4Mx1152;
    /// M and K suffixes allowed).
    #[arg(long, value_delimiter = ',')]
    sizes: Vec<String>,
    /// Timed runs per measurement (the median is reported).
    #[arg(long)]
    runs: Option<usize>,
    /// Python with numpy for the numpy comparison (default: LESV_PYTHON, .tools/venv, python3).
    #[arg(long)]
    python: Option<PathBuf>,
    #[arg(long)]
    no_fusion: bool,
    #[arg(long)]
    no_memory: bool,
    /// Directory for temporary scenes and volumes (default: the system temp directory).
    #[arg(long)]
    scratch: Option<PathBuf>,
}

fn parse_count(s: &str) -> Result<usize> {
    let s = s.trim().to_ascii_uppercase();
    let (digits, scale) = match s.strip_suffix('M') {
        Some(d) => (d, 1_000_000.0),
        None => match s.strip_suffix('K') {
            Some(d) => (d, 1_000.0),
            None => (s.as_str(), 1.0),
        },
    };
    let value: f64 = digits
        .parse()
        .map_err(|_| anyhow::anyhow!("{s:?} is not a count (e.g. 4M, 250K, 1000)"))?;
    Ok((value * scale) as usize)
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let Some((voxels, dim)) = s
        .to_ascii_lowercase()
        .split_once('x')
        .map(|(a, b)| (a.to_string(), b.to_string()))
    else {
        bail!("size {s:?} must be VOXELSxD, e.g. 1Mx256");
    };
    let (voxels, dim) = (parse_count(&voxels)?, parse_count(&dim)?);
    if voxels == 0 || dim == 0 {
        bail!("size {s:?} must have at least one voxel and one dimension");
    }
    Ok((voxels, dim))
}

pub fn run(args: BenchArgs) -> Result<()> {
    let mut options = if args.quick {
        BenchOptions::quick()
    } else {
        BenchOptions::full()
    };
    options.device = args.device;
    if !args.sizes.is_empty() {
        options.sizes = args
            .sizes
            .iter()
            .map(|s| parse_size(s))
            .collect::<Result<_>>()?;
    }
    if let Some(runs) = args.runs {
        options.runs = runs.max(1);
    }
    options.python = args.python;
    options.skip_fusion = args.no_fusion;
    options.skip_memory = args.no_memory;
    options.scratch = args.scratch;
    let report = bench::run(&options)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        bench::print(&report);
    }
    let failed = report.failed_checks();
    if !failed.is_empty() {
        bail!(
            "{} check(s) failed: {}",
            failed.len(),
            failed
                .iter()
                .map(|c| c.name.as_str())
                .collect::<Vec<_>>()
                .join("; ")
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_with_suffixes_and_reject_nonsense() {
        assert_eq!(parse_size("1Mx256").unwrap(), (1_000_000, 256));
        assert_eq!(parse_size("250kX64").unwrap(), (250_000, 64));
        assert_eq!(parse_size("4000x1152").unwrap(), (4000, 1152));
        assert!(parse_size("1M").is_err());
        assert!(parse_size("0x3").is_err());
        assert!(parse_size("ax3").is_err());
    }
}
