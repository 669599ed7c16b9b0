//! `shearflow bench`: ns per cell per step of the fluid step, min over repeats.
//!
//! Timing belongs here, never in tests. The machine may be shared, so each figure is the
//! minimum over `--repeats` timed blocks of `--steps` steps after warm-up steps.

use std::time::Instant;

use anyhow::{Result, bail};
use clap::Args;
use shearflow_solver::particles::{Motion, ParticleSpec, WallContact};
use shearflow_solver::{Fluid, Grid, InitialFlow, Model, ModelConfig, Polymer, Scene};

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
    let cpu = shearflow_runner::HostInfo::current().cpu_model;
    println!(
        "# shearflow bench: {cpu}; min of {} blocks{}",
        args.repeats,
        if args.particle {
            "; one free particle (a = 1/6, b = 1/24)"
        } else {
            ""
        }
    );
    if args.markdown {
        println!("| model | grid | threads | ms/step | ns/cell/step | steps/s | bytes/cell |");
        println!("|---|---|---|---|---|---|---|");
    } else {
        println!(
            "{:<10} {:>6} {:>7} {:>10} {:>13} {:>9} {:>10}",
            "model", "grid", "threads", "ms/step", "ns/cell/step", "steps/s", "bytes/cell"
        );
    }
    for name in &args.models {
        let fluid = fluid(name)?;
        for &n in &args.sizes {
            for &threads in &args.thread_counts {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()?;
                let (best, bytes, stages) = pool.install(|| measure(fluid, n, args));
                let cells = (n * n * n) as f64;
                let ns = best * 1e9 / cells;
                if args.markdown {
                    println!(
                        "| {name} | {n}³ | {threads} | {:.2} | {ns:.1} | {:.1} | {:.0} |",
                        best * 1e3,
                        1.0 / best,
                        bytes as f64 / cells
                    );
                } else {
                    println!(
                        "{name:<10} {:>6} {threads:>7} {:>10.2} {ns:>13.1} {:>9.1} {:>10.0}",
                        format!("{n}^3"),
                        best * 1e3,
                        1.0 / best,
                        bytes as f64 / cells
                    );
                }
                if let Some(st) = stages {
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
                    println!("    stages: {}", parts.join("; "));
                }
            }
        }
    }
    Ok(())
}

/// Minimum seconds per step, the model's bytes, and (if asked) stage times of one more block.
fn measure(
    fluid: Fluid,
    n: usize,
    args: &BenchArgs,
) -> (f64, usize, Option<shearflow_solver::StageTimes>) {
    let grid = Grid::new(n, n, n, 1.0 / n as f64);
    let cfg = ModelConfig {
        grid,
        fluid,
        initial: InitialFlow::Couette,
        dt: 5e-4,
    };
    let scene = if args.particle {
        Scene {
            particles: vec![ParticleSpec {
                a: 1.0 / 6.0,
                b: 1.0 / 24.0,
                position: [0.5, 0.0, 0.5],
                axis: [0.0, 0.31, 0.95],
                motion: Motion::Free,
            }],
            spacing: 1.0,
            contact: WallContact::default(),
        }
    } else {
        Scene::default()
    };
    let mut model = Model::with_scene(cfg, &scene).expect("benchmark configuration is valid");
    // Warm-up: the first step allocates the AB2 history; then time one step to size blocks.
    model.step();
    let t0 = Instant::now();
    model.step();
    let one = t0.elapsed().as_secs_f64();
    let steps = args
        .steps
        .unwrap_or_else(|| ((0.5 / one.max(1e-6)) as usize).clamp(2, 200));
    let mut best = f64::INFINITY;
    for _ in 0..args.repeats.max(1) {
        let t = Instant::now();
        for _ in 0..steps {
            model.step();
        }
        best = best.min(t.elapsed().as_secs_f64() / steps as f64);
    }
    let stages = args.profile.then(|| {
        model.enable_profiling();
        for _ in 0..steps {
            model.step();
        }
        model.stage_times().expect("profiling enabled")
    });
    (best, model.plan().bytes(), stages)
}
