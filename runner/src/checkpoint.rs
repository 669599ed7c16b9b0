//! Checkpoint files: the solver state of a run plus the outputs written up to it, framed,
//! checksummed and written durably, so that one file is enough to resume the run anywhere.
//!
//! Layout (all integers little-endian):
//!
//! ```text
//! 0      8 bytes   magic "SHFLCKPT"
//! 8      u32       format version (CHECKPOINT_FORMAT_VERSION)
//! 12     u32       header length H
//! 16     H bytes   header: u32 length + case hash (UTF-8, "blake3:…"), u64 step,
//!                  f64 t (IEEE bits), u64 payload length P
//! 16+H   P bytes   payload: u64 samples written, u64 length + series.csv bytes,
//!                  u8 flags (bit 0: particles.csv follows, bit 1: profiles.csv follows),
//!                  [u64 length + particles.csv bytes], [u64 length + profiles.csv bytes],
//!                  then the solver state
//!                  (shearflow_solver::checkpoint, its own codec version first)
//! end-32 32 bytes  BLAKE3 of every byte before it (magic, version, header, payload)
//! ```
//!
//! Files are `ckpt-{step:012}.sfck` in `OUT/checkpoints/`, written as `….sfck.tmp`, fsynced,
//! renamed, and the directory fsynced; older ones are deleted only after the new one is durable.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use shearflow_solver::{Model, RestoreError};

use crate::plan::RunPlan;

/// First bytes of every checkpoint file.
pub const CHECKPOINT_MAGIC: [u8; 8] = *b"SHFLCKPT";
/// Version of the file format written by this build (the solver state has its own).
pub const CHECKPOINT_FORMAT_VERSION: u32 = 1;
/// Extension of checkpoint files.
pub const CHECKPOINT_EXTENSION: &str = "sfck";
/// Checkpoints kept by default.
pub const DEFAULT_KEEP: usize = 3;
/// Sub-directory of a run's output directory holding its checkpoints.
pub const CHECKPOINT_DIR: &str = "checkpoints";

const TRAILER: usize = 32;
const PREAMBLE: usize = 16;
/// Longest header accepted (a case hash is ~71 bytes).
const MAX_HEADER: u32 = 4096;

/// When a run writes checkpoints and how many it keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CheckpointPolicy {
    /// Steps between checkpoints (at least 1).
    pub every_steps: u64,
    /// Newest checkpoints kept (at least 1).
    pub keep: usize,
}

impl CheckpointPolicy {
    /// The case's `run.checkpoint_every` rounded up to a whole number of steps (at least 1),
    /// keeping [`DEFAULT_KEEP`].
    pub fn from_plan(plan: &RunPlan) -> Self {
        Self {
            every_steps: crate::plan::checkpoint_every_steps(
                plan.case.checkpoint_every,
                plan.model.dt,
            ),
            keep: DEFAULT_KEEP,
        }
    }
}

/// A checkpoint that is durable on disk (passed to `RunOptions::on_checkpoint`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointInfo {
    /// The file.
    pub path: PathBuf,
    /// Step it holds.
    pub step: u64,
    /// Simulated time `step · dt`.
    pub t: f64,
    /// File size.
    pub bytes: u64,
    /// `blake3:` + hex of the whole file's bytes.
    pub blake3: String,
}

/// The header of a verified checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointHeader {
    /// File format version.
    pub version: u32,
    /// Case hash of the run that wrote it.
    pub case_hash: String,
    /// Step it holds.
    pub step: u64,
    /// Simulated time.
    pub t: f64,
    /// Payload bytes.
    pub payload_bytes: u64,
    /// File size.
    pub bytes: u64,
    /// `blake3:` + hex of the whole file's bytes.
    pub blake3: String,
}

/// A checkpoint [`newest_valid_checkpoint`] passed over, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedCheckpoint {
    /// The file.
    pub path: PathBuf,
    /// Why it cannot be used.
    pub reason: String,
}

/// A checkpoint that cannot be written, read or used.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// Reading or writing the file (or its directory) failed.
    #[error("checkpoint {path}: {source}")]
    Io {
        /// File or directory.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file does not start with the checkpoint magic bytes.
    #[error("{path} is not a shearflow checkpoint (bad magic bytes)")]
    NotACheckpoint {
        /// File.
        path: PathBuf,
    },
    /// Written in another format version.
    #[error("{path}: checkpoint format version {found}, this build reads version {expected} only")]
    Version {
        /// File.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Version this build reads.
        expected: u32,
    },
    /// The file is shorter than its header says.
    #[error("{path} is truncated: {found} bytes, the header announces {expected}")]
    Truncated {
        /// File.
        path: PathBuf,
        /// Bytes the header announces.
        expected: u64,
        /// Bytes present.
        found: u64,
    },
    /// The stored checksum does not match the bytes.
    #[error(
        "{path}: checksum mismatch (stored {stored}, computed {computed}): the file is corrupt"
    )]
    Checksum {
        /// File.
        path: PathBuf,
        /// Checksum in the trailer.
        stored: String,
        /// Checksum of the bytes.
        computed: String,
    },
    /// Written by a run of another case.
    #[error("{path} belongs to case {found}, not to this case {expected}")]
    CaseMismatch {
        /// File.
        path: PathBuf,
        /// Case hash in the file.
        found: String,
        /// Case hash of the plan.
        expected: String,
    },
    /// Written by a run of the same case at another time step: an `"auto"` step that a later
    /// build chooses differently. Resuming it would go on at another Δt, silently.
    #[error(
        "{path} holds step {step} at t = {t}, but this plan's step {dt} puts step {step} at t = {planned}: it was written with another time step"
    )]
    StepMismatch {
        /// File.
        path: PathBuf,
        /// Step in the file.
        step: u64,
        /// Simulated time in the file.
        t: f64,
        /// This plan's time step.
        dt: f64,
        /// `step · dt` of this plan.
        planned: f64,
    },
    /// The bytes pass the checksum but do not decode to a state of this plan.
    #[error("{path}: {reason}")]
    Malformed {
        /// File.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

impl CheckpointError {
    fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
        move |source| CheckpointError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// The outputs of a run up to a checkpoint, embedded in it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunOutputs {
    /// Samples written.
    pub samples: u64,
    /// Bytes of `series.csv`.
    pub series_csv: Vec<u8>,
    /// Bytes of `particles.csv` (`None` without particles).
    pub particles_csv: Option<Vec<u8>>,
    /// Bytes of `profiles.csv` (`None` unless the case asks for profiles). A checkpoint
    /// without them is byte-identical to one of a build before profiles existed.
    pub profiles_csv: Option<Vec<u8>>,
}

/// A checkpoint read back: the model ready to step, the outputs to rewrite, and its header.
#[derive(Debug)]
pub struct Restored {
    /// Header (verified).
    pub header: CheckpointHeader,
    /// The model at `header.step`, workspace rebuilt.
    pub model: Model,
    /// Outputs written up to `header.step`.
    pub outputs: RunOutputs,
}

/// `ckpt-{step:012}.sfck`: the name of the checkpoint of `step`, as the runner writes it, the
/// worker stages and downloads it and the service stores it.
pub fn checkpoint_name(step: u64) -> String {
    format!("ckpt-{step:012}.{CHECKPOINT_EXTENSION}")
}

/// `dir/ckpt-{step:012}.sfck`.
pub fn checkpoint_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(checkpoint_name(step))
}

/// The step of a checkpoint file name ([`checkpoint_name`]), `None` for any other name.
pub fn checkpoint_step(name: &str) -> Option<u64> {
    let digits = name
        .strip_prefix("ckpt-")?
        .strip_suffix(CHECKPOINT_EXTENSION)?
        .strip_suffix('.')?;
    (digits.len() == 12 && digits.bytes().all(|b| b.is_ascii_digit()))
        .then(|| digits.parse().ok())
        .flatten()
}

/// The checkpoint files of `dir` with their steps, newest first (none if `dir` is missing).
pub fn list_checkpoints(dir: &Path) -> Result<Vec<(u64, PathBuf)>, CheckpointError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(CheckpointError::io(dir)(e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(CheckpointError::io(dir))?;
        if let Some(step) = entry.file_name().to_str().and_then(checkpoint_step) {
            out.push((step, entry.path()));
        }
    }
    out.sort_by_key(|e| std::cmp::Reverse(e.0));
    Ok(out)
}

/// A writer that hashes what passes through it.
struct Hashing<W> {
    inner: W,
    hasher: blake3::Hasher,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        Ok(n)
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.inner.write_all(buf)?;
        self.hasher.update(buf);
        Ok(())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

fn hex(hash: &blake3::Hash) -> String {
    format!("blake3:{}", hash.to_hex())
}

fn header_bytes(case_hash: &str, step: u64, t: f64, payload: u64) -> Vec<u8> {
    let mut h = Vec::with_capacity(4 + case_hash.len() + 24);
    h.extend_from_slice(&(case_hash.len() as u32).to_le_bytes());
    h.extend_from_slice(case_hash.as_bytes());
    h.extend_from_slice(&step.to_le_bytes());
    h.extend_from_slice(&t.to_bits().to_le_bytes());
    h.extend_from_slice(&payload.to_le_bytes());
    h
}

/// Writes the checkpoint of `model` and `outputs` into `dir` durably (temporary file, fsync,
/// rename, directory fsync) and returns what was written. On failure the temporary file is
/// removed and every earlier checkpoint is left as it was.
pub fn write_checkpoint(
    dir: &Path,
    plan: &RunPlan,
    model: &Model,
    outputs: &RunOutputs,
) -> Result<CheckpointInfo, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(CheckpointError::io(dir))?;
    let step = model.state().step;
    let path = checkpoint_path(dir, step);
    let tmp = path.with_extension(format!("{CHECKPOINT_EXTENSION}.tmp"));
    let result = write_file(&tmp, plan, model, outputs).and_then(|(bytes, blake3)| {
        std::fs::rename(&tmp, &path).map_err(CheckpointError::io(&path))?;
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(CheckpointError::io(dir))?;
        Ok(CheckpointInfo {
            path: path.clone(),
            step,
            t: model.time(),
            bytes,
            blake3,
        })
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn write_file(
    tmp: &Path,
    plan: &RunPlan,
    model: &Model,
    outputs: &RunOutputs,
) -> Result<(u64, String), CheckpointError> {
    let io = CheckpointError::io(tmp);
    let file = File::create(tmp).map_err(CheckpointError::io(tmp))?;
    let mut payload = 8 + 8 + outputs.series_csv.len() as u64 + 1;
    for p in [&outputs.particles_csv, &outputs.profiles_csv]
        .into_iter()
        .flatten()
    {
        payload += 8 + p.len() as u64;
    }
    payload += model.encoded_state_len();
    let header = header_bytes(&plan.case_hash, model.state().step, model.time(), payload);
    let mut w = Hashing {
        inner: BufWriter::with_capacity(1 << 20, file),
        hasher: blake3::Hasher::new(),
    };
    let body = (|| -> std::io::Result<()> {
        w.write_all(&CHECKPOINT_MAGIC)?;
        w.write_all(&CHECKPOINT_FORMAT_VERSION.to_le_bytes())?;
        w.write_all(&(header.len() as u32).to_le_bytes())?;
        w.write_all(&header)?;
        w.write_all(&outputs.samples.to_le_bytes())?;
        w.write_all(&(outputs.series_csv.len() as u64).to_le_bytes())?;
        w.write_all(&outputs.series_csv)?;
        let flags = u8::from(outputs.particles_csv.is_some())
            | (u8::from(outputs.profiles_csv.is_some()) << 1);
        w.write_all(&[flags])?;
        for p in [&outputs.particles_csv, &outputs.profiles_csv]
            .into_iter()
            .flatten()
        {
            w.write_all(&(p.len() as u64).to_le_bytes())?;
            w.write_all(p)?;
        }
        model.encode_state(&mut w)?;
        Ok(())
    })();
    body.map_err(CheckpointError::io(tmp))?;
    let checksum = w.hasher.finalize();
    let mut whole = w.hasher.clone();
    whole.update(checksum.as_bytes());
    let mut inner = w.inner;
    inner
        .write_all(checksum.as_bytes())
        .and_then(|_| inner.flush())
        .map_err(CheckpointError::io(tmp))?;
    let file = inner
        .into_inner()
        .map_err(|e| CheckpointError::io(tmp)(e.into_error()))?;
    file.sync_all().map_err(io)?;
    let bytes = (PREAMBLE + header.len() + TRAILER) as u64 + payload;
    Ok((bytes, hex(&whole.finalize())))
}

/// A checkpoint file read into memory and checked: magic, version, length, checksum and
/// case hash. Returns the header, the file's bytes and where the payload lies in them.
fn read_verified(
    path: &Path,
    plan: &RunPlan,
) -> Result<(CheckpointHeader, Vec<u8>, std::ops::Range<usize>), CheckpointError> {
    let data = std::fs::read(path).map_err(CheckpointError::io(path))?;
    let found = data.len() as u64;
    let truncated = |expected: u64| CheckpointError::Truncated {
        path: path.to_path_buf(),
        expected,
        found,
    };
    if data.len() < 8 || data[..8] != CHECKPOINT_MAGIC {
        if data.len() < 8 && CHECKPOINT_MAGIC.starts_with(&data) {
            return Err(truncated(PREAMBLE as u64));
        }
        return Err(CheckpointError::NotACheckpoint {
            path: path.to_path_buf(),
        });
    }
    if data.len() < PREAMBLE {
        return Err(truncated(PREAMBLE as u64));
    }
    let u32_at = |at: usize| u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
    let version = u32_at(8);
    if version != CHECKPOINT_FORMAT_VERSION {
        return Err(CheckpointError::Version {
            path: path.to_path_buf(),
            found: version,
            expected: CHECKPOINT_FORMAT_VERSION,
        });
    }
    let malformed = |reason: String| CheckpointError::Malformed {
        path: path.to_path_buf(),
        reason,
    };
    let hlen = u32_at(12);
    if hlen > MAX_HEADER {
        return Err(malformed(format!("header length {hlen}")));
    }
    let hlen = hlen as usize;
    if data.len() < PREAMBLE + hlen {
        return Err(truncated((PREAMBLE + hlen + TRAILER) as u64));
    }
    let header = &data[PREAMBLE..PREAMBLE + hlen];
    let hash_len = if hlen >= 4 {
        u32::from_le_bytes(header[..4].try_into().expect("4 bytes")) as usize
    } else {
        usize::MAX
    };
    if hash_len > hlen || hlen != 4 + hash_len + 24 {
        return Err(malformed(format!("header of {hlen} bytes")));
    }
    let case_hash = String::from_utf8_lossy(&header[4..4 + hash_len]).into_owned();
    let u64_at = |at: usize| u64::from_le_bytes(header[at..at + 8].try_into().expect("8 bytes"));
    let step = u64_at(4 + hash_len);
    let t = f64::from_bits(u64_at(12 + hash_len));
    let payload_bytes = u64_at(20 + hash_len);
    let expected = (PREAMBLE + hlen + TRAILER) as u64 + payload_bytes;
    if found < expected {
        return Err(truncated(expected));
    }
    if found > expected {
        return Err(malformed(format!(
            "{} bytes after the end announced by the header",
            found - expected
        )));
    }
    let end = data.len() - TRAILER;
    let mut hasher = blake3::Hasher::new();
    hasher.update(&data[..end]);
    let computed = hasher.finalize();
    let stored: [u8; 32] = data[end..].try_into().expect("32 bytes");
    if computed.as_bytes() != &stored {
        return Err(CheckpointError::Checksum {
            path: path.to_path_buf(),
            stored: hex(&blake3::Hash::from_bytes(stored)),
            computed: hex(&computed),
        });
    }
    if case_hash != plan.case_hash && plan.continues.as_ref() != Some(&case_hash) {
        return Err(CheckpointError::CaseMismatch {
            path: path.to_path_buf(),
            found: case_hash,
            expected: plan.case_hash.clone(),
        });
    }
    // The header's time is `step · dt` of the run that wrote it (`Model::time`), bit for bit.
    let planned = step as f64 * plan.model.dt;
    if t.to_bits() != planned.to_bits() {
        return Err(CheckpointError::StepMismatch {
            path: path.to_path_buf(),
            step,
            t,
            dt: plan.model.dt,
            planned,
        });
    }
    let header = CheckpointHeader {
        version,
        case_hash,
        step,
        t,
        payload_bytes,
        bytes: found,
        blake3: hex(&hasher.update(&data[end..]).finalize()),
    };
    Ok((header, data, PREAMBLE + hlen..end))
}

/// Checks a checkpoint file against a plan: magic bytes, format version, length, checksum and
/// case hash. The state itself is decoded only on restore.
pub fn verify_checkpoint(path: &Path, plan: &RunPlan) -> Result<CheckpointHeader, CheckpointError> {
    read_verified(path, plan).map(|(h, _, _)| h)
}

/// The newest checkpoint of `dir` that passes [`verify_checkpoint`], and every newer one that
/// did not, with the reason (`None` when there is none, or `dir` does not exist).
pub fn newest_valid_checkpoint(
    dir: &Path,
    plan: &RunPlan,
) -> (Option<PathBuf>, Vec<SkippedCheckpoint>) {
    let mut skipped = Vec::new();
    let files = match list_checkpoints(dir) {
        Ok(f) => f,
        Err(e) => {
            skipped.push(SkippedCheckpoint {
                path: dir.to_path_buf(),
                reason: e.to_string(),
            });
            return (None, skipped);
        }
    };
    for (_, path) in files {
        match verify_checkpoint(&path, plan) {
            Ok(_) => return (Some(path), skipped),
            Err(e) => skipped.push(SkippedCheckpoint {
                path,
                reason: e.to_string(),
            }),
        }
    }
    (None, skipped)
}

/// Reads, verifies and decodes a checkpoint of `plan`: the model at its step (workspace
/// rebuilt) and the outputs up to it.
pub fn restore_checkpoint(path: &Path, plan: &RunPlan) -> Result<Restored, CheckpointError> {
    let (header, data, range) = read_verified(path, plan)?;
    let payload = &data[range];
    let malformed = |reason: String| CheckpointError::Malformed {
        path: path.to_path_buf(),
        reason,
    };
    let short = || malformed("payload ends inside the embedded outputs".into());
    let mut at = 0usize;
    let mut take = |n: usize| -> Result<&[u8], CheckpointError> {
        let s = payload
            .get(at..at.checked_add(n).ok_or_else(short)?)
            .ok_or_else(short)?;
        at += n;
        Ok(s)
    };
    let u64_of = |b: &[u8]| u64::from_le_bytes(b.try_into().expect("8 bytes"));
    let samples = u64_of(take(8)?);
    let len = usize::try_from(u64_of(take(8)?)).map_err(|_| short())?;
    let series_csv = take(len)?.to_vec();
    let flags = take(1)?[0];
    if flags > 3 {
        return Err(malformed(format!("output flags {flags}")));
    }
    let mut embedded = |present: bool| -> Result<Option<Vec<u8>>, CheckpointError> {
        if !present {
            return Ok(None);
        }
        let len = usize::try_from(u64_of(take(8)?)).map_err(|_| short())?;
        Ok(Some(take(len)?.to_vec()))
    };
    let particles_csv = embedded(flags & 1 != 0)?;
    let profiles_csv = embedded(flags & 2 != 0)?;
    let state = &payload[at..];
    let model = Model::restore(plan.model, &plan.scene, state)
        .map_err(|e: RestoreError| malformed(format!("solver state: {e}")))?;
    if model.state().step != header.step {
        return Err(malformed(format!(
            "header says step {}, the state holds step {}",
            header.step,
            model.state().step
        )));
    }
    Ok(Restored {
        header,
        model,
        outputs: RunOutputs {
            samples,
            series_csv,
            particles_csv,
            profiles_csv,
        },
    })
}

/// Deletes the checkpoints of `dir` older than the newest `keep` at or before `step` (newer
/// ones, left by an attempt that went further, are replaced when the run reaches them), and
/// stale temporary files. Called only after the checkpoint of `step` is durable.
pub(crate) fn prune(dir: &Path, step: u64, keep: usize) -> Result<(), CheckpointError> {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let name = entry.file_name();
            let stale = name
                .to_str()
                .and_then(|n| n.strip_suffix(".tmp"))
                .and_then(checkpoint_step)
                .is_some_and(|s| s < step);
            if stale {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    let files = list_checkpoints(dir)?;
    for (_, path) in files
        .into_iter()
        .filter(|(s, _)| *s <= step)
        .skip(keep.max(1))
    {
        match std::fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(CheckpointError::io(&path)(e)),
        }
    }
    Ok(())
}
