//! `provenance.json`: how a run's outputs were made.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::plan::RunPlan;
use crate::run::Outcome;

/// The build that ran the case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildInfo {
    /// Crate version of the solver.
    pub version: String,
    /// Git commit of the source tree (`unknown` outside a checkout).
    pub git_commit: String,
    /// Whether tracked files differed from the commit.
    pub git_dirty: bool,
    /// Cargo profile (`release`, `debug`).
    pub profile: String,
    /// Target architecture.
    pub arch: String,
    /// SIMD features compiled in.
    pub target_features: Vec<String>,
}

impl BuildInfo {
    /// This binary's build.
    pub fn current() -> Self {
        let mut target_features = Vec::new();
        macro_rules! feature {
            ($($f:literal),*) => {$(
                if cfg!(target_feature = $f) {
                    target_features.push($f.to_string());
                }
            )*};
        }
        feature!("sse2", "sse4.2", "avx", "avx2", "fma", "avx512f", "neon");
        Self {
            version: env!("CARGO_PKG_VERSION").into(),
            git_commit: env!("SHEARFLOW_GIT_COMMIT").into(),
            git_dirty: env!("SHEARFLOW_GIT_DIRTY") == "true",
            profile: env!("SHEARFLOW_BUILD_PROFILE").into(),
            arch: std::env::consts::ARCH.into(),
            target_features,
        }
    }
}

/// The machine that ran the case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostInfo {
    /// Host name.
    pub hostname: String,
    /// CPU model name.
    pub cpu_model: String,
    /// Logical CPUs.
    pub logical_cpus: usize,
    /// The instruction set the solver's row kernels ran with on this machine
    /// (`shearflow_solver::simd::level`; the results are the same bit for bit either way).
    /// Empty in provenance written before it was recorded.
    #[serde(default)]
    pub simd: String,
}

impl HostInfo {
    /// This machine.
    pub fn current() -> Self {
        let hostname = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .or_else(|_| std::fs::read_to_string("/etc/hostname"))
            .map(|s| s.trim().to_string())
            .unwrap_or_else(|_| "unknown".into());
        let cpu_model = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|m| m.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        Self {
            hostname,
            cpu_model,
            logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
            simd: shearflow_solver::simd::level().into(),
        }
    }
}

/// One output file with its size and hash.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutputFile {
    /// Bytes.
    pub bytes: u64,
    /// `blake3:` + hex.
    pub blake3: String,
}

impl OutputFile {
    /// Size and hash of the file at `path`.
    pub fn of(path: &Path) -> std::io::Result<Self> {
        let data = std::fs::read(path)?;
        Ok(Self {
            bytes: data.len() as u64,
            blake3: format!("blake3:{}", blake3::hash(&data).to_hex()),
        })
    }
}

/// The provenance record of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Format tag.
    pub format: String,
    /// The canonical case (every default applied).
    pub case: serde_json::Value,
    /// Hash of its canonical JSON.
    pub case_hash: String,
    /// The plan: stages, fields, memory, time step and limits.
    pub plan: RunPlan,
    /// The build.
    pub build: BuildInfo,
    /// The machine.
    pub host: HostInfo,
    /// Threads the solver used.
    pub threads: usize,
    /// Start time (RFC 3339, UTC).
    pub started_at: String,
    /// End time (RFC 3339, UTC).
    pub ended_at: String,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
    /// Steps taken.
    pub steps: u64,
    /// Simulated time reached.
    pub t: f64,
    /// How the run ended.
    pub outcome: Outcome,
    /// Every output file but this one.
    pub outputs: BTreeMap<String, OutputFile>,
    /// The checkpoint this attempt resumed from (`None`: it started at step 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resumed_from: Option<ResumedFrom>,
    /// Checkpoints this attempt wrote.
    #[serde(default)]
    pub checkpoints_written: u64,
    /// The estimate of the whole run from step 0 (`shearflow_runner::estimate`) on the
    /// calibration the run was given, beside the actual `wall_seconds` of this attempt; its
    /// `wall_seconds` is absent where the run had no calibration. Absent in provenance
    /// written before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<shearflow_protocol::Estimate>,
}

/// The checkpoint a run resumed from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumedFrom {
    /// File name (`ckpt-{step:012}.sfck`).
    pub file: String,
    /// Step it held.
    pub step: u64,
    /// Simulated time it held.
    pub t: f64,
    /// `blake3:` + hex of the file.
    pub blake3: String,
}

impl Provenance {
    /// Format tag written by this version.
    pub const FORMAT: &'static str = "shearflow-provenance/1";
}
