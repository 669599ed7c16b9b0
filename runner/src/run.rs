//! The time loop: steps, samples, health checks, outputs.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use shearflow_solver::particles::ParticleSample;
use shearflow_solver::{Model, Sample, SolverError};

use crate::plan::RunPlan;
use crate::provenance::{BuildInfo, HostInfo, OutputFile, Provenance};

/// Header of `series.csv` (the particle columns follow when the scene has particles).
pub const SERIES_HEADER: &str = "t,step,wall_shear_stress,n1,max_divergence,min_eig_b";
/// The particle columns of `series.csv`: means over the particles.
pub const PARTICLE_COLUMNS: &str = "mean_abs_yp,mean_abs_px,mean_abs_py,mean_abs_pz";
/// Header of `particles.csv`: one row per particle per sample.
pub const PARTICLES_HEADER: &str = "t,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz";

/// Steps between health checks when samples are further apart.
const HEALTH_EVERY: u64 = 100;

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "outcome", rename_all = "kebab-case")]
pub enum Outcome {
    /// Reached `t_end`.
    Completed,
    /// Stopped on request (Ctrl-C, cancel); the outputs hold every sample up to the stop.
    Interrupted,
    /// A field blew up; nothing after the last healthy sample was written.
    Diverged {
        /// Simulated time of detection.
        time: f64,
        /// Step of detection.
        step: u64,
        /// Field.
        field: String,
        /// Cell `(i, j, k)`.
        cell: [usize; 3],
        /// Offending value.
        value: f64,
    },
}

impl Outcome {
    /// `completed`, `interrupted` or `diverged`.
    pub fn name(&self) -> &'static str {
        match self {
            Outcome::Completed => "completed",
            Outcome::Interrupted => "interrupted",
            Outcome::Diverged { .. } => "diverged",
        }
    }
}

/// Failure to run at all (as opposed to a run that ended badly, see [`Outcome`]).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The solver refused the configuration.
    #[error(transparent)]
    Config(#[from] shearflow_solver::ConfigError),
    /// An output could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// Callback of every written sample: the fluid sample and the particles' samples.
pub type SampleHook<'a> = Box<dyn FnMut(&Sample, &[ParticleSample]) + 'a>;

/// Hooks of a run.
pub struct RunOptions<'a> {
    /// Set to stop at the next step boundary.
    pub stop: Arc<AtomicBool>,
    /// Called after every sample is written, with the particles' samples (empty without).
    pub on_sample: SampleHook<'a>,
    /// Called after every step with the step count and the simulated time.
    pub on_step: Box<dyn FnMut(u64, f64) + 'a>,
}

impl std::fmt::Debug for RunOptions<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunOptions")
            .field("stop", &self.stop)
            .finish_non_exhaustive()
    }
}

impl Default for RunOptions<'_> {
    fn default() -> Self {
        Self {
            stop: Arc::new(AtomicBool::new(false)),
            on_sample: Box::new(|_, _| {}),
            on_step: Box::new(|_, _| {}),
        }
    }
}

/// What a run produced.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    /// How it ended.
    pub outcome: Outcome,
    /// Steps taken.
    pub steps: u64,
    /// Samples written.
    pub samples: u64,
    /// Last healthy sample.
    pub last: Option<Sample>,
    /// Wall-clock seconds.
    pub wall_seconds: f64,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A float in its shortest round-trip form, plain for moderate magnitudes and with an
/// exponent otherwise; equal numbers give equal bytes.
pub(crate) fn fmt_float(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-4..1e7).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Simulated time `step · dt` printed to 12 significant digits (it is a product of two
/// exact numbers; the last bits of the product are noise to a reader).
pub(crate) fn fmt_time(t: f64) -> String {
    if t == 0.0 {
        return "0".into();
    }
    let digits = 11 - t.abs().log10().floor() as i32;
    let scale = 10f64.powi(digits.max(0));
    fmt_float((t * scale).round() / scale)
}

/// One `series.csv` row (with the particle means when there are particles).
fn series_row(s: &Sample, particles: &[ParticleSample]) -> String {
    let mut row = format!(
        "{},{},{},{},{},{}",
        fmt_time(s.t),
        s.step,
        fmt_float(s.wall_shear_stress),
        fmt_float(s.n1),
        fmt_float(s.max_divergence),
        fmt_float(s.min_eig_b)
    );
    if !particles.is_empty() {
        let n = particles.len() as f64;
        let mean = |f: &dyn Fn(&ParticleSample) -> f64| particles.iter().map(f).sum::<f64>() / n;
        let cols = [
            mean(&|p| p.position[1].abs()),
            mean(&|p| p.axis[0].abs()),
            mean(&|p| p.axis[1].abs()),
            mean(&|p| p.axis[2].abs()),
        ];
        for c in cols {
            row.push(',');
            row.push_str(&fmt_float(c));
        }
    }
    row.push('\n');
    row
}

/// The `particles.csv` rows of one sample.
fn particle_rows(t: f64, particles: &[ParticleSample]) -> String {
    let mut out = String::new();
    for (id, p) in particles.iter().enumerate() {
        out.push_str(&fmt_time(t));
        out.push(',');
        out.push_str(&id.to_string());
        for x in p
            .position
            .iter()
            .chain(&p.axis)
            .chain(&p.velocity)
            .chain(&p.omega)
        {
            out.push(',');
            out.push_str(&fmt_float(*x));
        }
        out.push('\n');
    }
    out
}

/// Runs the plan, writing `series.csv` and `provenance.json` into `out`.
pub fn run(plan: &RunPlan, out: &Path, mut opts: RunOptions<'_>) -> Result<RunReport, RunError> {
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let started_at = chrono::Utc::now();
    let clock = Instant::now();
    let mut model = Model::with_scene(plan.model, &plan.scene)?;
    let with_particles = !plan.scene.particles.is_empty();
    let series_path = out.join("series.csv");
    let particles_path = out.join("particles.csv");
    let file = File::create(&series_path).map_err(io_err(&series_path))?;
    let mut series = BufWriter::new(file);
    if with_particles {
        writeln!(series, "{SERIES_HEADER},{PARTICLE_COLUMNS}")
    } else {
        writeln!(series, "{SERIES_HEADER}")
    }
    .map_err(io_err(&series_path))?;
    let mut particles_out = if with_particles {
        let file = File::create(&particles_path).map_err(io_err(&particles_path))?;
        let mut w = BufWriter::new(file);
        writeln!(w, "{PARTICLES_HEADER}").map_err(io_err(&particles_path))?;
        Some(w)
    } else {
        None
    };
    let mut samples = 0u64;
    let mut last = None;
    let mut write_sample =
        |s: &Sample, model: &Model, series: &mut BufWriter<File>| -> Result<(), RunError> {
            let ps = model.particle_samples();
            if let Some(w) = particles_out.as_mut() {
                w.write_all(particle_rows(s.t, &ps).as_bytes())
                    .and_then(|_| w.flush())
                    .map_err(io_err(&particles_path))?;
            }
            series
                .write_all(series_row(s, &ps).as_bytes())
                .and_then(|_| series.flush())
                .map_err(io_err(&series_path))?;
            samples += 1;
            Ok(())
        };
    let first = model.sample();
    let mut outcome = Outcome::Completed;
    match model.check_health(Some(&first)) {
        Ok(()) => {
            write_sample(&first, &model, &mut series)?;
            (opts.on_sample)(&first, &model.particle_samples());
            last = Some(first);
        }
        Err(e) => outcome = diverged(e),
    }
    while outcome == Outcome::Completed && model.state().step < plan.total_steps {
        if opts.stop.load(Ordering::Relaxed) {
            outcome = Outcome::Interrupted;
            break;
        }
        model.step();
        let step = model.state().step;
        (opts.on_step)(step, model.time());
        let sampling = step % plan.steps_per_sample == 0 || step == plan.total_steps;
        if sampling {
            let s = model.sample();
            if let Err(e) = model.check_health(Some(&s)) {
                outcome = diverged(e);
                break;
            }
            write_sample(&s, &model, &mut series)?;
            (opts.on_sample)(&s, &model.particle_samples());
            last = Some(s);
        } else if step % HEALTH_EVERY == 0
            && let Err(e) = model.check_health(None)
        {
            outcome = diverged(e);
            break;
        }
    }
    drop(series);
    let wall_seconds = clock.elapsed().as_secs_f64();
    let mut outputs = BTreeMap::new();
    outputs.insert(
        "series.csv".to_string(),
        OutputFile::of(&series_path).map_err(io_err(&series_path))?,
    );
    if with_particles {
        outputs.insert(
            "particles.csv".to_string(),
            OutputFile::of(&particles_path).map_err(io_err(&particles_path))?,
        );
    }
    let provenance = Provenance {
        format: Provenance::FORMAT.into(),
        case: serde_json::from_str(&plan.case.canonical_json()).expect("canonical JSON parses"),
        case_hash: plan.case_hash.clone(),
        plan: plan.clone(),
        build: BuildInfo::current(),
        host: HostInfo::current(),
        threads: rayon::current_num_threads(),
        started_at: started_at.to_rfc3339(),
        ended_at: chrono::Utc::now().to_rfc3339(),
        wall_seconds,
        steps: model.state().step,
        t: model.time(),
        outcome: outcome.clone(),
        outputs,
    };
    let prov_path = out.join("provenance.json");
    let tmp = out.join("provenance.json.tmp");
    let text = serde_json::to_string_pretty(&provenance).expect("provenance serialises");
    std::fs::write(&tmp, text).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, &prov_path).map_err(io_err(&prov_path))?;
    Ok(RunReport {
        outcome,
        steps: model.state().step,
        samples,
        last,
        wall_seconds,
    })
}

fn diverged(e: SolverError) -> Outcome {
    match e {
        SolverError::Diverged {
            time,
            step,
            field,
            cell,
            value,
        } => Outcome::Diverged {
            time,
            step,
            field,
            cell,
            value,
        },
    }
}
