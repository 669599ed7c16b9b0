//! `shearflow bench`: ns per cell per step of the fluid step, min over repeats.
//!
//! Timing belongs here, never in tests. The machine may be shared, so each figure is the
//! minimum over `--repeats` timed blocks of `--steps` steps after warm-up steps.

use std::time::Instant;

use anyhow::{Result, bail};

use crate::out::outln;
use clap::Args;
use shearflow_solver::particles::{
    Motion, ParticleSpec, RandomPlacement, Spheroid, WallContact, place_random,
};
use shearflow_solver::{
    ConformationArithmetic, Fluid, Formulation, Grid, InitialFlow, Model, ModelConfig, Polymer,
    Scene,
};

#[derive(Args, Debug)]
pub(crate) struct BenchArgs {
    /// Cells per direction of the cubic grids.
    #[arg(long, value_delimiter = ',', default_value = "32,64,128")]
    sizes: Vec<usize>,
    /// Thread counts.
    #[arg(long = "thread-counts", value_delimiter = ',', default_value = "1,2")]
    thread_counts: Vec<usize>,
    /// Models: newtonian, oldroyd-b, giesekus.
    #[arg(long, value_delimiter = ',', default_value = "newtonian,giesekus")]
    models: Vec<String>,
    /// Steps per timed block (default: about 0.5 s of work per block).
    #[arg(long)]
    steps: Option<usize>,
    /// Timed blocks; the minimum is reported.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Print a Markdown table instead of plain columns.
    #[arg(long)]
    markdown: bool,
    /// Also print the share of each stage (from an extra profiled block).
    #[arg(long)]
    profile: bool,
    /// Add one particle: the paper's spheroid (a = 1/6, b = 1/24) at the centre, p0 = (0, 0.31,
    /// 0.95), free.
    #[arg(long)]
    particle: bool,
    /// Add N of the paper's spheroids (a = 1/6, b = 1/24) instead, free, placed as
    /// `[random_particles]` places them (seeded, non-overlapping, gaps >= d_c = h; seed
    /// [`PARTICLES_SEED`]), and print the share of the step that the particle stages take
    /// (from `--repeats` more profiled blocks, each stage's minimum over them).
    #[arg(long, value_name = "N", conflicts_with = "particle")]
    particles: Option<usize>,
    /// Measure checkpoints instead: write (with fsync) and restore time and file size for the
    /// Giesekus case with the paper's spheroid at each size (`--sizes`, default 64,128 here),
    /// and their cost against the run at `checkpoint_every = 10` with `dt = "auto"`.
    #[arg(long)]
    checkpoint: bool,
    /// Directory for the checkpoint files of `--checkpoint` (default: the system temp dir).
    #[arg(long)]
    checkpoint_dir: Option<std::path::PathBuf>,
    /// Instruction sets of the row kernels to measure, one table row each: `auto` (the widest
    /// the CPU has: AVX2 where present) and/or `generic` (SSE2). `generic,auto` measures both,
    /// interleaved per grid, so that the comparison sees the same load. The results are
    /// bit-identical either way.
    #[arg(long, value_delimiter = ',', default_value = "auto")]
    simd: Vec<SimdChoice>,
    /// Arithmetic of the conformation update to measure, one table row each (viscoelastic
    /// models only): `f64` (the default) and/or `f32` (the case option
    /// `numerics.conformation_arithmetic`). `f64,f32` measures both, interleaved per grid.
    #[arg(long, value_delimiter = ',', default_value = "f64")]
    conformation: Vec<ArithmeticChoice>,
    /// Formulation of the constitutive equation to measure, one table row each (viscoelastic
    /// models, f64 arithmetic only): `conformation` (the default) and/or `log` (the case
    /// option `fluid.formulation`). `conformation,log` measures both, interleaved per grid.
    #[arg(long, value_delimiter = ',', default_value = "conformation")]
    formulation: Vec<FormulationChoice>,
    /// Calibrate this machine for estimates instead (about 40 s on 2 cores): ns per cell and
    /// step, per sample and for the set-up of each model (Newtonian, Oldroyd-B, Giesekus) at
    /// 16, 32, 64 and 96 cells (`--sizes` overrides), the same for Giesekus in the log
    /// formulation (`log_points`, which Oldroyd-B's log cases use too), the extra cost per
    /// step of one free particle (the paper's spheroid) and the checkpoint write speed, with
    /// the solver threads of `--threads`; written as JSON to `--calibration`.
    #[arg(long)]
    calibrate: bool,
    /// Where `--calibrate` writes (default: $SHEARFLOW_CALIBRATION, else
    /// $XDG_STATE_HOME/shearflow/calibration.json, else ~/.local/state/shearflow/calibration.json).
    #[arg(long, value_name = "PATH")]
    calibration: Option<std::path::PathBuf>,
}

/// `--conformation`: the arithmetic of the conformation update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum ArithmeticChoice {
    /// Double precision throughout.
    F64,
    /// Fluxes, velocity gradient and rate in single precision.
    F32,
}

impl ArithmeticChoice {
    fn solver(self) -> ConformationArithmetic {
        match self {
            Self::F64 => ConformationArithmetic::F64,
            Self::F32 => ConformationArithmetic::F32,
        }
    }
}

/// `--formulation`: the variable the constitutive equation is solved for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum FormulationChoice {
    /// `C = B - I` (the paper's update).
    Conformation,
    /// `log B` (Fattal & Kupferman).
    Log,
}

impl FormulationChoice {
    fn solver(self) -> Formulation {
        match self {
            Self::Conformation => Formulation::Conformation,
            Self::Log => Formulation::Log,
        }
    }
}

/// `--simd`: which copy of the row kernels runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum SimdChoice {
    /// The widest instruction set the CPU has.
    Auto,
    /// The generic x86-64 one (SSE2).
    Generic,
}

fn fluid(name: &str) -> Result<Fluid> {
    Ok(match name {
        "newtonian" => Fluid::newtonian(0.5),
        "oldroyd-b" => Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer {
                de: 1.0,
                alpha: 0.0,
            }),
        },
        "giesekus" => Fluid {
            re: 0.5,
            eta_r: 0.091,
            polymer: Some(Polymer {
                de: 1.0,
                alpha: 0.2,
            }),
        },
        other => bail!("unknown model {other:?} (newtonian, oldroyd-b, giesekus)"),
    })
}

pub(crate) fn bench(args: &BenchArgs) -> Result<()> {
    if args.checkpoint {
        return bench_checkpoint(args);
    }
    if args.calibrate {
        return calibrate(args);
    }
    let cpu = shearflow_runner::HostInfo::current().cpu_model;
    outln!(
        "# shearflow bench: {cpu} (row kernels: {}); min of {} blocks{}",
        shearflow_solver::simd::level(),
        args.repeats,
        match (args.particle, args.particles) {
            (true, _) => "; one free particle (a = 1/6, b = 1/24)".to_string(),
            (false, Some(count)) => format!(
                "; {count} free particles (a = 1/6, b = 1/24), random placement, seed {PARTICLES_SEED}"
            ),
            (false, None) => String::new(),
        }
    )?;
    let simd_col = args.simd.len() > 1
        || args.simd != [SimdChoice::Auto]
        || args.conformation != [ArithmeticChoice::F64]
        || args.formulation != [FormulationChoice::Conformation];
    if args.markdown {
        outln!(
            "| model | grid | threads |{} ms/step | ns/cell/step (min) | max | CPU ns/cell/step | steps/s | bytes/cell |",
            if simd_col { " row kernels |" } else { "" }
        )?;
        outln!(
            "|---|---|---|{}---|---|---|---|---|---|",
            if simd_col { "---|" } else { "" }
        )?;
    } else {
        outln!(
            "{:<10} {:>6} {:>7} {:>8} {:>10} {:>13} {:>8} {:>9} {:>9} {:>10}",
            "model",
            "grid",
            "threads",
            "kernels",
            "ms/step",
            "ns/cell/step",
            "max",
            "CPU ns",
            "steps/s",
            "bytes/cell"
        )?;
    }
    let mut triads = Vec::new();
    for &threads in &args.thread_counts {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        triads.push((threads, pool.install(|| triad_bandwidth(args.repeats))));
    }
    for name in &args.models {
        let fluid = fluid(name)?;
        for &n in &args.sizes {
            for &threads in &args.thread_counts {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()?;
                let polymer = fluid.polymer.is_some();
                let runs = args.simd.iter().flat_map(|&s| {
                    args.conformation
                        .iter()
                        .filter(move |&&a| a == ArithmeticChoice::F64 || polymer)
                        .flat_map(move |&a| {
                            args.formulation
                                .iter()
                                .filter(move |&&f| {
                                    f == FormulationChoice::Conformation
                                        || (polymer && a == ArithmeticChoice::F64)
                                })
                                .map(move |&f| (s, a, f))
                        })
                });
                for (choice, arithmetic, formulation) in runs {
                    shearflow_solver::simd::set_enabled(choice == SimdChoice::Auto);
                    let kernels = match (choice, arithmetic, formulation) {
                        (SimdChoice::Auto, _, FormulationChoice::Log) => "auto/log",
                        (SimdChoice::Generic, _, FormulationChoice::Log) => "gen/log",
                        (SimdChoice::Auto, ArithmeticChoice::F64, _) => "auto",
                        (SimdChoice::Generic, ArithmeticChoice::F64, _) => "generic",
                        (SimdChoice::Auto, ArithmeticChoice::F32, _) => "auto/f32",
                        (SimdChoice::Generic, ArithmeticChoice::F32, _) => "gen/f32",
                    };
                    let (timing, bytes, stages, streamed) = pool.install(|| {
                        measure(fluid, n, arithmetic.solver(), formulation.solver(), args)
                    })?;
                    shearflow_solver::simd::set_enabled(true);
                    let cells = (n * n * n) as f64;
                    let per_cell = |s: f64| s * 1e9 / cells;
                    let (ns, max, cpu) = (
                        per_cell(timing.wall_min),
                        per_cell(timing.wall_max),
                        per_cell(timing.cpu_min),
                    );
                    if args.markdown {
                        outln!(
                            "| {name} | {n}³ | {threads} |{} {:.2} | {ns:.1} | {max:.1} | {cpu:.1} | {:.1} | {:.0} |",
                            if simd_col {
                                format!(" {kernels} |")
                            } else {
                                String::new()
                            },
                            timing.wall_min * 1e3,
                            1.0 / timing.wall_min,
                            bytes as f64 / cells
                        )?;
                    } else {
                        outln!(
                            "{name:<10} {:>6} {threads:>7} {kernels:>8} {:>10.2} {ns:>13.1} {max:>8.1} {cpu:>9.1} {:>9.1} {:>10.0}",
                            format!("{n}^3"),
                            timing.wall_min * 1e3,
                            1.0 / timing.wall_min,
                            bytes as f64 / cells
                        )?;
                    }
                    if let (Some(st), Some(count)) = (&stages, args.particles) {
                        particle_share(st, count, cells, timing.wall_min)?;
                    }
                    if let Some(st) = stages.filter(|_| args.profile) {
                        let total: f64 = st.seconds.iter().sum();
                        let parts: Vec<String> = shearflow_solver::STAGES
                            .iter()
                            .zip(st.seconds)
                            .filter(|(_, s)| *s > 0.0)
                            .map(|(name, s)| {
                                format!(
                                    "{name} {:.2} ms ({:.0} %)",
                                    s * 1e3 / st.steps as f64,
                                    100.0 * s / total
                                )
                            })
                            .collect();
                        outln!("    stages: {}", parts.join("; "))?;
                        let gbs = triads
                            .iter()
                            .find(|(t, _)| *t == threads)
                            .map_or(f64::NAN, |t| t.1);
                        roofline(&st, &streamed, cells, gbs)?;
                    }
                }
            }
        }
    }
    for (threads, gbs) in triads {
        outln!(
            "# triad a = b + s c over 3 x {} MiB, {threads} thread(s): {gbs:.1} GB/s (best of {}; 24 bytes per element)",
            (TRIAD_LEN * 8) >> 20,
            args.repeats.max(1)
        )?;
    }
    Ok(())
}

/// One roofline-style line per stage: its time per cell against the floor of the bytes it
/// streams ([`Model::streamed_bytes`]) at the triad bandwidth measured in the same run.
fn roofline(
    st: &shearflow_solver::StageTimes,
    streamed: &[f64; shearflow_solver::STAGE_COUNT],
    cells: f64,
    gbs: f64,
) -> Result<()> {
    for ((name, s), bytes) in shearflow_solver::STAGES
        .iter()
        .zip(st.seconds)
        .zip(streamed)
    {
        if *bytes == 0.0 || s == 0.0 {
            continue;
        }
        let ns = s * 1e9 / (st.steps as f64 * cells);
        let floor = bytes / gbs;
        outln!(
            "    roofline: {name}: {ns:.1} ns/cell, {bytes:.0} B/cell streamed -> floor {floor:.1} ns/cell at {gbs:.1} GB/s ({:.1}x the floor)",
            ns / floor
        )?;
    }
    Ok(())
}

/// Seconds per step over the timed blocks, the model's bytes, (if asked, or with `--particles`)
/// stage times of one more block, and the bytes per cell each stage streams.
fn measure(
    fluid: Fluid,
    n: usize,
    conformation: ConformationArithmetic,
    formulation: Formulation,
    args: &BenchArgs,
) -> Result<(
    Timing,
    usize,
    Option<shearflow_solver::StageTimes>,
    [f64; shearflow_solver::STAGE_COUNT],
)> {
    let grid = Grid::new(n, n, n, 1.0 / n as f64);
    let cfg = ModelConfig {
        grid,
        fluid,
        initial: InitialFlow::Couette,
        dt: 5e-4,
        conformation,
        formulation,
    };
    let scene = match (args.particle, args.particles) {
        (true, _) => paper_particle(),
        (false, Some(count)) => random_particles(&grid, count)?,
        (false, None) => Scene::default(),
    };
    let mut model = Model::with_scene(cfg, &scene)?;
    // Warm-up: the first step allocates the AB2 history; then time one step to size blocks.
    model.step();
    let (timing, steps) = min_step_seconds(&mut model, args.steps, args.repeats);
    // One profiled block; with --particles `repeats` of them, each stage's minimum kept (on a
    // shared machine the minimum of each is the least disturbed).
    let blocks = if args.particles.is_some() {
        args.repeats.max(1)
    } else {
        1
    };
    let stages = (args.profile || args.particles.is_some()).then(|| {
        model.enable_profiling();
        let mut best: Option<shearflow_solver::StageTimes> = None;
        let mut before = [0.0; shearflow_solver::STAGE_COUNT];
        for _ in 0..blocks {
            for _ in 0..steps {
                model.step();
            }
            let total = model.stage_times().expect("profiling enabled");
            let mut block = total;
            for ((b, t), prev) in block.seconds.iter_mut().zip(total.seconds).zip(&mut before) {
                *b = t - *prev;
                *prev = t;
            }
            block.steps = steps as u64;
            best = Some(match best {
                None => block,
                Some(mut m) => {
                    for (m, b) in m.seconds.iter_mut().zip(block.seconds) {
                        *m = m.min(b);
                    }
                    m
                }
            });
        }
        best.expect("at least one block")
    });
    Ok((timing, model.plan().bytes(), stages, model.streamed_bytes()))
}

/// The seed of `--particles`' placement.
const PARTICLES_SEED: u64 = 54;

/// `count` of the paper's spheroids (a = 1/6, b = 1/24) on `grid`, free and neutrally buoyant,
/// placed as the planner places `[random_particles]`: seeded random sequential addition with
/// gaps of at least the contact's activation distance d_c from the walls and each other.
fn random_particles(grid: &Grid, count: usize) -> Result<Scene> {
    let shape = Spheroid::new(1.0 / 6.0, 1.0 / 24.0)?;
    let contact = WallContact::default();
    let size = [grid.nx as f64 * grid.h, grid.ly(), grid.nz as f64 * grid.h];
    let request = RandomPlacement {
        count,
        a: shape.a,
        b: shape.b,
        seed: PARTICLES_SEED,
        gap: contact.activation_cells * grid.h,
    };
    let particles = place_random(size, &[], &request)?
        .into_iter()
        .map(|p| ParticleSpec {
            a: shape.a,
            b: shape.b,
            position: p.position,
            axis: p.axis,
            motion: Motion::Free,
            density_ratio: 1.0,
        })
        .collect();
    Ok(Scene {
        particles,
        spacing: 1.0,
        contact,
        kernel: Default::default(),
    })
}

/// The line of `--particles`: the particle stages' share of the profiled blocks (each stage's
/// minimum over them; spreading,
/// rigid-body projection with its interpolation, pair search, contact, correction with its
/// spreading, kinematics), each stage's time per step, and ns/cell/step of the timed blocks.
fn particle_share(
    st: &shearflow_solver::StageTimes,
    count: usize,
    cells: f64,
    step_seconds: f64,
) -> Result<()> {
    use shearflow_solver::stages::Needs;
    let total: f64 = st.seconds.iter().sum();
    let particles = particle_seconds(st);
    let steps = st.steps.max(1) as f64;
    let parts: Vec<String> = shearflow_solver::STAGES
        .iter()
        .filter(|s| {
            matches!(
                s.needs,
                Needs::Particles | Needs::FreeParticle | Needs::Pairs
            )
        })
        .map(|s| format!("{} {:.2}", s.stage, st.get(s.stage) * 1e3 / steps))
        .collect();
    outln!(
        "    particles: {count}; particle stages {:.2} ms/step = {:.1} % of the step ({} ms/step); step {:.1} ns/cell",
        particles * 1e3 / steps,
        100.0 * particles / total,
        parts.join(", "),
        step_seconds * 1e9 / cells
    )?;
    Ok(())
}

/// The case of the checkpoint benchmark: Giesekus (De = 1, alpha = 0.2, eta_r = 0.091,
/// Re = 0.5) on `n` cells with the paper's spheroid, free, `dt = "auto"`, checkpoint_every 10.
fn checkpoint_case(n: usize) -> Result<shearflow_runner::RunPlan> {
    let toml = format!(
        r#"
name = "checkpoint-bench"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091
[numerics]
cells = {n}
[run]
t_end = 100.0
sample_every = 0.1
checkpoint_every = 10.0
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "free"
"#
    );
    let case = shearflow_api::Case::from_toml_str(&toml)?;
    let resolved = case
        .validate()
        .map_err(|p| anyhow::anyhow!("benchmark case invalid: {p:?}"))?;
    shearflow_runner::plan(&resolved, &shearflow_runner::Resources::detect())
        .map_err(|p| anyhow::anyhow!("benchmark case cannot run here: {p:?}"))
}

/// `shearflow bench --checkpoint`: min over `--repeats` of the checkpoint write (temporary
/// file, fsync, rename, directory fsync) and of the restore (read, checksum, decode, model
/// and workspace rebuilt), the file size, the step time, and the write's share of the run.
fn bench_checkpoint(args: &BenchArgs) -> Result<()> {
    use shearflow_runner::{CheckpointPolicy, RunOutputs, restore_checkpoint, write_checkpoint};
    let sizes: Vec<usize> = if args.sizes == [32, 64, 128] {
        vec![64, 128]
    } else {
        args.sizes.clone()
    };
    let base = args
        .checkpoint_dir
        .clone()
        .unwrap_or_else(std::env::temp_dir)
        .join(format!("shearflow-bench-checkpoint-{}", std::process::id()));
    let cpu = shearflow_runner::HostInfo::current().cpu_model;
    outln!(
        "# shearflow bench --checkpoint: {cpu}; {} threads; min of {} runs; files in {}",
        rayon::current_num_threads(),
        args.repeats,
        base.display()
    )?;
    outln!(
        "| grid | nodes | file MiB | write ms | write MB/s | restore ms | ms/step | dt | steps per checkpoint | write / run |"
    )?;
    outln!("|---|---|---|---|---|---|---|---|---|---|")?;
    for n in sizes {
        let plan = checkpoint_case(n)?;
        let policy = CheckpointPolicy::from_plan(&plan);
        let mut model = Model::with_scene(plan.model, &plan.scene)?;
        model.step();
        model.step();
        let step_s = min_step_seconds(&mut model, args.steps, args.repeats)
            .0
            .wall_min;
        // the embedded outputs at t = 10: 100 samples of series.csv and particles.csv rows
        let s = model.sample();
        let p = model.particle_samples()[0];
        let mut outputs = RunOutputs {
            samples: 100,
            series_csv: Vec::new(),
            particles_csv: Some(Vec::new()),
            profiles_csv: None,
        };
        for _ in 0..100 {
            let row = format!(
                "{},{},{},{},{},{},{},{},{},{}\n",
                s.t,
                s.step,
                s.wall_shear_stress,
                s.n1,
                s.max_divergence,
                s.min_eig_b,
                p.position[1],
                p.axis[0],
                p.axis[1],
                p.axis[2]
            );
            outputs.series_csv.extend_from_slice(row.as_bytes());
            let mut prow = format!("{},0", s.t);
            for x in p
                .position
                .iter()
                .chain(&p.axis)
                .chain(&p.velocity)
                .chain(&p.omega)
            {
                prow += &format!(",{x}");
            }
            prow.push('\n');
            if let Some(pc) = outputs.particles_csv.as_mut() {
                pc.extend_from_slice(prow.as_bytes());
            }
        }
        let dir = base.join(format!("{n}"));
        let (mut write_s, mut restore_s, mut bytes) = (f64::INFINITY, f64::INFINITY, 0);
        for _ in 0..args.repeats.max(1) {
            let t = Instant::now();
            let info = write_checkpoint(&dir, &plan, &model, &outputs)?;
            write_s = write_s.min(t.elapsed().as_secs_f64());
            bytes = info.bytes;
            let t = Instant::now();
            let restored = restore_checkpoint(&info.path, &plan)?;
            restore_s = restore_s.min(t.elapsed().as_secs_f64());
            if restored.model.state() != model.state() {
                bail!("restored state differs at {n}^3");
            }
            drop(restored);
            std::fs::remove_file(&info.path)?;
        }
        let _ = std::fs::remove_dir_all(&dir);
        let run_s = policy.every_steps as f64 * step_s;
        outln!(
            "| {n}³ | {} | {:.1} | {:.0} | {:.0} | {:.0} | {:.1} | {:.3e} | {} | {:.3} % |",
            plan.solver.particle_nodes.iter().sum::<usize>(),
            bytes as f64 / 1048576.0,
            write_s * 1e3,
            bytes as f64 / write_s / 1e6,
            restore_s * 1e3,
            step_s * 1e3,
            plan.model.dt,
            policy.every_steps,
            100.0 * write_s / run_s
        )?;
    }
    let _ = std::fs::remove_dir_all(&base);
    Ok(())
}

/// The paper's spheroid (a = 1/6, b = 1/24) at the centre, p0 = (0, 0.31, 0.95), free.
fn paper_particle() -> Scene {
    Scene {
        particles: vec![ParticleSpec {
            a: 1.0 / 6.0,
            b: 1.0 / 24.0,
            position: [0.5, 0.0, 0.5],
            axis: [0.0, 0.31, 0.95],
            motion: Motion::Free,
            density_ratio: 1.0,
        }],
        spacing: 1.0,
        contact: WallContact::default(),
        kernel: Default::default(),
    }
}

/// Timed blocks per calibration point (the minimum is kept).
const CALIBRATION_REPEATS: usize = 5;
/// Wall time of one timed block of a calibration point, seconds.
const CALIBRATION_BLOCK_S: f64 = 0.2;

/// One model on one grid: (seconds per step, per sample, of set-up), the minimum over
/// [`CALIBRATION_REPEATS`].
fn calibration_timing(fluid: Fluid, n: usize, formulation: Formulation) -> Result<(f64, f64, f64)> {
    let cfg = ModelConfig {
        grid: Grid::new(n, n, n, 1.0 / n as f64),
        fluid,
        initial: InitialFlow::Couette,
        dt: 5e-4,
        conformation: Default::default(),
        formulation,
    };
    let t = Instant::now();
    let mut model = Model::with_scene(cfg, &Scene::default())?;
    let built = t.elapsed().as_secs_f64();
    let t = Instant::now();
    model.step();
    let first = t.elapsed().as_secs_f64();
    let t = Instant::now();
    model.step();
    let one = t.elapsed().as_secs_f64();
    let steps = ((CALIBRATION_BLOCK_S / one.max(1e-6)) as usize).clamp(2, 200);
    let step = min_step_seconds(&mut model, Some(steps), CALIBRATION_REPEATS)
        .0
        .wall_min;
    let mut sample = f64::INFINITY;
    for _ in 0..CALIBRATION_REPEATS {
        let t = Instant::now();
        let s = model.sample();
        model.check_health(Some(&s))?;
        std::hint::black_box(model.particle_samples());
        sample = sample.min(t.elapsed().as_secs_f64());
    }
    // set-up: building the model, and the first step's time beyond a steady one (the AB2
    // history it allocates; zero where the noise hides it)
    Ok((step, sample, built + (first - step).max(0.0)))
}

/// The paper's spheroid in `fluid` on `n` cells: (its nodes, seconds per step of the
/// particle stages), the minimum over [`CALIBRATION_REPEATS`] profiled blocks (the stage
/// clock of `Model::enable_profiling`, not a difference of two noisy step times).
fn particle_timing(fluid: Fluid, n: usize) -> Result<(usize, f64)> {
    let cfg = ModelConfig {
        grid: Grid::new(n, n, n, 1.0 / n as f64),
        fluid,
        initial: InitialFlow::Couette,
        dt: 5e-4,
        conformation: Default::default(),
        formulation: Default::default(),
    };
    let mut model = Model::with_scene(cfg, &paper_particle())?;
    model.step();
    let t = Instant::now();
    model.step();
    let steps = ((CALIBRATION_BLOCK_S / t.elapsed().as_secs_f64().max(1e-6)) as u64).clamp(2, 200);
    model.enable_profiling();
    let mut best = f64::INFINITY;
    let mut before = 0.0;
    for _ in 0..CALIBRATION_REPEATS {
        for _ in 0..steps {
            model.step();
        }
        let total = model.stage_times().map_or(0.0, |s| particle_seconds(&s));
        best = best.min((total - before) / steps as f64);
        before = total;
    }
    Ok((model.plan().particle_nodes.iter().sum(), best.max(0.0)))
}

/// Seconds in the stages that only a scene with particles runs (spreading, the rigid-body
/// projection, pair search, contact, correction, kinematics), from a stage profile.
fn particle_seconds(times: &shearflow_solver::StageTimes) -> f64 {
    use shearflow_solver::stages::Needs;
    shearflow_solver::STAGES
        .iter()
        .filter(|s| {
            matches!(
                s.needs,
                Needs::Particles | Needs::FreeParticle | Needs::Pairs
            )
        })
        .map(|s| times.get(s.stage))
        .sum()
}

/// `shearflow bench --calibrate`: the calibration of this machine (see [`BenchArgs`]).
fn calibrate(args: &BenchArgs) -> Result<()> {
    use shearflow_protocol::{CALIBRATION_FORMAT, Calibration, CalibrationPoint};
    let sizes: Vec<usize> = if args.sizes == [32, 64, 128] {
        vec![16, 32, 64, 96]
    } else {
        args.sizes.clone()
    };
    let path = match &args.calibration {
        Some(p) => p.clone(),
        None => crate::estimate::default_calibration_path()?,
    };
    let build = shearflow_runner::BuildInfo::current();
    let host = shearflow_runner::HostInfo::current();
    let threads = rayon::current_num_threads();
    outln!(
        "# shearflow bench --calibrate: {} (row kernels: {}), {threads} thread(s); min of {CALIBRATION_REPEATS} blocks of ~{CALIBRATION_BLOCK_S} s",
        host.cpu_model,
        host.simd
    )?;
    outln!(
        "{:<10} {:>5} {:>13} {:>13} {:>12} {:>7} {:>16}",
        "model",
        "grid",
        "ns/cell/step",
        "sample ns/c",
        "setup ns/c",
        "nodes",
        "particle ns/step"
    )?;
    let started = Instant::now();
    // once-per-process work (thread pool, FFT planner, page faults) before the first point
    calibration_timing(fluid("giesekus")?, 16, Formulation::Conformation)?;
    let mut points = Vec::new();
    for name in ["newtonian", "oldroyd-b", "giesekus"] {
        let fluid = fluid(name)?;
        for &n in &sizes {
            let cells = (n * n * n) as f64;
            let (step, sample, setup) = calibration_timing(fluid, n, Formulation::Conformation)?;
            // The particle needs b >= 1 h (24 cells) to be planned at all.
            let particle = if n >= 24 {
                let (nodes, seconds) = particle_timing(fluid, n)?;
                Some((nodes, seconds * 1e9))
            } else {
                None
            };
            let point = CalibrationPoint {
                model: name.into(),
                cells: u32::try_from(n)?,
                ns_per_cell_step: step * 1e9 / cells,
                sample_ns_per_cell: sample * 1e9 / cells,
                setup_ns_per_cell: setup * 1e9 / cells,
                particle_nodes: particle.map(|p| u32::try_from(p.0)).transpose()?,
                particle_ns_per_step: particle.map(|p| p.1),
            };
            outln!(
                "{name:<10} {:>5} {:>13.1} {:>13.1} {:>12.1} {:>7} {:>16}",
                format!("{n}^3"),
                point.ns_per_cell_step,
                point.sample_ns_per_cell,
                point.setup_ns_per_cell,
                particle.map_or("-".into(), |p| p.0.to_string()),
                particle.map_or("-".into(), |p| format!("{:.0}", p.1))
            )?;
            points.push(point);
        }
    }
    // The log form (`fluid.formulation = "log"`): Giesekus stands for Oldroyd-B too (the
    // estimate falls back on it; α = 0 changes one product of the update), and a particle
    // costs what it costs in the conformation form (its stages do not touch the polymer).
    let mut log_points = Vec::new();
    for &n in &sizes {
        let cells = (n * n * n) as f64;
        let (step, sample, setup) = calibration_timing(fluid("giesekus")?, n, Formulation::Log)?;
        let point = CalibrationPoint {
            model: "giesekus".into(),
            cells: u32::try_from(n)?,
            ns_per_cell_step: step * 1e9 / cells,
            sample_ns_per_cell: sample * 1e9 / cells,
            setup_ns_per_cell: setup * 1e9 / cells,
            particle_nodes: None,
            particle_ns_per_step: None,
        };
        outln!(
            "{:<10} {:>5} {:>13.1} {:>13.1} {:>12.1} {:>7} {:>16}",
            "giesekus, log",
            format!("{n}^3"),
            point.ns_per_cell_step,
            point.sample_ns_per_cell,
            point.setup_ns_per_cell,
            "-",
            "-"
        )?;
        log_points.push(point);
    }
    let checkpoint_bytes_per_second = checkpoint_speed(&path)?;
    outln!(
        "checkpoint writes: {:.0} MB/s; {:.1} s in all",
        checkpoint_bytes_per_second / 1e6,
        started.elapsed().as_secs_f64()
    )?;
    let calibration = Calibration {
        format: CALIBRATION_FORMAT.into(),
        version: build.version,
        git_commit: build.git_commit,
        cpu_model: host.cpu_model,
        logical_cpus: u32::try_from(host.logical_cpus)?,
        simd: host.simd,
        threads: u32::try_from(threads)?,
        measured_at: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        checkpoint_bytes_per_second,
        points,
        log_points,
    };
    crate::estimate::save_calibration(&path, &calibration)?;
    outln!("calibration written to {}", path.display())?;
    Ok(())
}

/// Bytes per second of a checkpoint write (temporary file, fsync, rename, directory fsync):
/// the best of two writes of the 48-cell Giesekus case with the paper's spheroid, into the
/// directory the calibration goes to.
fn checkpoint_speed(calibration: &std::path::Path) -> Result<f64> {
    use shearflow_runner::{RunOutputs, write_checkpoint};
    let dir = calibration
        .parent()
        .map_or_else(std::env::temp_dir, std::path::Path::to_path_buf)
        .join(format!("calibration-checkpoints-{}", std::process::id()));
    let plan = checkpoint_case(48)?;
    let mut model = Model::with_scene(plan.model, &plan.scene)?;
    model.step();
    let outputs = RunOutputs {
        samples: 0,
        series_csv: Vec::new(),
        particles_csv: Some(Vec::new()),
        profiles_csv: None,
    };
    let mut best = 0.0_f64;
    for _ in 0..2 {
        let t = Instant::now();
        let info = write_checkpoint(&dir, &plan, &model, &outputs);
        let elapsed = t.elapsed().as_secs_f64();
        match info {
            Ok(info) => {
                best = best.max(info.bytes as f64 / elapsed.max(1e-9));
                let _ = std::fs::remove_file(&info.path);
            }
            Err(e) => {
                let _ = std::fs::remove_dir_all(&dir);
                return Err(e.into());
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(best)
}

/// Seconds per step: one timed step sizes blocks of ≈ 0.5 s (`steps` overrides, 2..=200
/// steps), then the minimum over `repeats` blocks. Returns it and the block length.
fn min_step_seconds(model: &mut Model, steps: Option<usize>, repeats: usize) -> (Timing, usize) {
    let t0 = Instant::now();
    model.step();
    let one = t0.elapsed().as_secs_f64();
    let steps = steps.unwrap_or_else(|| ((0.5 / one.max(1e-6)) as usize).clamp(2, 200));
    let mut timing = Timing {
        wall_min: f64::INFINITY,
        wall_max: 0.0,
        cpu_min: f64::INFINITY,
    };
    for _ in 0..repeats.max(1) {
        let (t, c) = (Instant::now(), cpu_seconds());
        for _ in 0..steps {
            model.step();
        }
        let wall = t.elapsed().as_secs_f64() / steps as f64;
        timing.wall_min = timing.wall_min.min(wall);
        timing.wall_max = timing.wall_max.max(wall);
        timing.cpu_min = timing.cpu_min.min((cpu_seconds() - c) / steps as f64);
    }
    (timing, steps)
}

/// Seconds per step over the timed blocks of [`min_step_seconds`].
#[derive(Debug, Clone, Copy)]
struct Timing {
    /// Wall time of the fastest block.
    wall_min: f64,
    /// Wall time of the slowest block (the spread).
    wall_max: f64,
    /// CPU time of the whole process (every thread) in the block that used least: on a shared
    /// machine it grows much less with the load than the wall time does. With several threads
    /// it includes the time rayon's idle workers spin.
    cpu_min: f64,
}

/// CPU time of this process so far (every thread), in seconds.
fn cpu_seconds() -> f64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::ProcessCPUTime);
    t.tv_sec as f64 + 1e-9 * t.tv_nsec as f64
}

/// Doubles per array of the triad: 3 × 64 MiB, far beyond any cache of the machines we use.
const TRIAD_LEN: usize = 8 << 20;

/// A STREAM-like triad `a[i] = b[i] + s·c[i]` on the current rayon pool: the best of `repeats`
/// passes, in GB/s at 24 bytes per element (STREAM's count: the write-allocate read of `a` is
/// not counted). The memory-bandwidth reference that the stage figures are set against.
fn triad_bandwidth(repeats: usize) -> f64 {
    use rayon::prelude::*;
    let b = vec![1.0_f64; TRIAD_LEN];
    let c = vec![2.0_f64; TRIAD_LEN];
    let mut a = vec![0.0_f64; TRIAD_LEN];
    let s = std::hint::black_box(3.0);
    let chunk = 1 << 14;
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) + 1 {
        let t = Instant::now();
        a.par_chunks_mut(chunk)
            .zip(b.par_chunks(chunk).zip(c.par_chunks(chunk)))
            .for_each(|(a, (b, c))| {
                for ((a, b), c) in a.iter_mut().zip(b).zip(c) {
                    *a = b + s * c;
                }
            });
        best = best.min(t.elapsed().as_secs_f64());
        std::hint::black_box(&a);
    }
    (24 * TRIAD_LEN) as f64 / best / 1e9
}
