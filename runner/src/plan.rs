//! The plan of a run: a resolved case turned into a solver configuration, with every numerical
//! limit checked before anything is allocated.

use serde::{Deserialize, Serialize};
use shearflow_api::{Problem, ResolvedCase, ResolvedFluid, TimeStep};
use shearflow_solver::params::{AUTO_SAFETY, InitialFlow as SolverInitial};
use shearflow_solver::particles::{Kernel, Motion, ParticleSpec, WallContact};
use shearflow_solver::{
    COUPLING_CRITICAL, Fluid, Grid, Limit, ModelConfig, Plan, Polymer, Scene, StepLimit,
    coupling_accuracy, coupling_limit, coupling_ratio, step_limits,
};

/// Smallest semi-minor axis, in cells, that the solver resolves: with nodes spaced h, a
/// smaller b leaves fewer than two nodes across the minor axis, and the trilinear kernel (2h
/// wide) could not tell the particle from a point force.
pub const MIN_CELLS_PER_SEMI_MINOR_AXIS: f64 = 1.0;

/// What the machine offers a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resources {
    /// Memory a run may use, in bytes.
    pub memory_bytes: u64,
}

impl Resources {
    /// The memory this machine has available now (`MemAvailable` of /proc/meminfo), or 8 GiB
    /// where that cannot be read.
    pub fn detect() -> Self {
        let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u64>().ok())
                .map(|kb| kb * 1024)
        });
        Self {
            memory_bytes: available.unwrap_or(8 << 30),
        }
    }
}

/// How the time step was chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "choice", rename_all = "kebab-case")]
pub enum DtChoice {
    /// `dt = "auto"`: the binding limit times the safety factor, shortened so that a whole
    /// number of steps fits each sample interval.
    Auto {
        /// The limit that binds.
        binding: Limit,
        /// Safety factor applied to it.
        safety: f64,
    },
    /// A step given in the case, checked against every limit.
    Fixed,
}

/// Something the plan accepts but a user should know before spending the run on it: a fixed
/// step above an accuracy limit ([`Limit::is_stability`] false), with the error measured there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanWarning {
    /// RFC 6901 JSON pointer to the field it is about (`/numerics/dt`).
    pub pointer: String,
    /// The accuracy limit the step exceeds.
    pub limit: Limit,
    /// The case's value of the limit's dimensionless number (`ν_s Δt/h²` for the particle
    /// coupling).
    pub value: f64,
    /// The bound it exceeds.
    pub bound: f64,
    /// What it means: the value, the bound and the error measured at that value.
    pub message: String,
}

impl std::fmt::Display for PlanWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.pointer, self.message)
    }
}

/// Everything a run needs, decided before it starts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunPlan {
    /// The case with every default applied.
    pub case: ResolvedCase,
    /// Its hash (`blake3:` + hex of the canonical JSON).
    pub case_hash: String,
    /// The solver configuration.
    pub model: ModelConfig,
    /// The particles.
    #[serde(default)]
    pub scene: Scene,
    /// How `model.dt` was chosen.
    pub dt_choice: DtChoice,
    /// Every time-step limit, smallest first (no safety factor).
    pub limits: Vec<StepLimit>,
    /// What the plan accepts but warns about (a fixed step above an accuracy limit).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<PlanWarning>,
    /// Steps to `t_end`.
    pub total_steps: u64,
    /// Steps between samples.
    pub steps_per_sample: u64,
    /// Stages, fields, memory.
    pub solver: Plan,
}

impl RunPlan {
    /// A human-readable summary (printed at the start of a run and by `shearflow validate`).
    pub fn describe(&self) -> String {
        let c = &self.case;
        let g = &self.model.grid;
        let mut s = String::new();
        let name = c.name.as_deref().unwrap_or("(unnamed)");
        s += &format!("case {name} ({})\n", self.case_hash);
        s += &format!("  fluid: {} (Re = {}", self.solver.model, c.re);
        match c.fluid {
            ResolvedFluid::Newtonian => s += ")\n",
            ResolvedFluid::OldroydB { de, eta_r } => {
                s += &format!(", De = {de}, eta_r = {eta_r})\n")
            }
            ResolvedFluid::Giesekus { de, alpha, eta_r } => {
                s += &format!(", De = {de}, alpha = {alpha}, eta_r = {eta_r})\n")
            }
        }
        for note in &c.notes {
            s += &format!("  note: {note}\n");
        }
        s += &format!(
            "  grid: {} x {} x {} cells (h = 1/{}), {} cells\n",
            g.nx,
            g.ny,
            g.nz,
            (1.0 / g.h).round(),
            g.cells()
        );
        let dt = self.model.dt;
        match &self.dt_choice {
            DtChoice::Auto { binding, safety } => {
                s += &format!("  dt = {dt:.4e} (auto: {safety} x the {binding} limit)\n")
            }
            DtChoice::Fixed => s += &format!("  dt = {dt:.4e} (fixed)\n"),
        }
        for l in &self.limits {
            let kind = if l.limit.is_stability() {
                ""
            } else {
                " (accuracy)"
            };
            s += &format!("    limit {}{kind}: dt <= {:.4e}\n", l.limit, l.dt_max);
        }
        for w in &self.warnings {
            s += &format!("  warning: {w}\n");
        }
        s += &format!(
            "  steps: {} to t_end = {}, a sample every {} steps\n",
            self.total_steps, c.t_end, self.steps_per_sample
        );
        s += "  stages:\n";
        for st in &self.solver.stages {
            s += &format!("    - {st}\n");
        }
        s += &format!(
            "  fields: {} arrays, {:.1} MiB (+ {:.1} MiB solver buffers)\n",
            self.solver.fields.len(),
            self.solver.field_bytes as f64 / 1048576.0,
            self.solver.solver_bytes as f64 / 1048576.0
        );
        for f in &self.solver.fields {
            s += &format!("    - {} ({} values)\n", f.name, f.values);
        }
        s
    }
}

/// Plans a run of a validated case, or lists every reason it cannot run here.
pub fn plan(case: &ResolvedCase, resources: &Resources) -> Result<RunPlan, Vec<Problem>> {
    let mut problems = Vec::new();
    if case.particles.len() > 1 {
        problems.push(Problem::new(
            "/particles",
            format!(
                "{} particles: pair collisions (Lin-Han distance + DEM) are not implemented yet, so a case holds at most one particle",
                case.particles.len()
            ),
        ));
    }
    if case.random_particles.is_some() {
        problems.push(Problem::new(
            "/random_particles",
            "random particle placement is not implemented yet (it needs the pair collisions); list the particle explicitly",
        ));
    }
    let mut specs = Vec::new();
    for (n, p) in case.particles.iter().enumerate() {
        let cells = p.b / case.h;
        if cells < MIN_CELLS_PER_SEMI_MINOR_AXIS {
            problems.push(Problem::new(
                format!("/particles/{n}/b"),
                format!(
                    "b = {} is {cells:.2} cells on this grid; the solver needs at least {MIN_CELLS_PER_SEMI_MINOR_AXIS} cell per semi-minor axis (fewer leaves under two Lagrangian nodes across the minor axis); use at least {} cells",
                    p.b,
                    (MIN_CELLS_PER_SEMI_MINOR_AXIS * case.domain.ly / p.b).ceil()
                ),
            ));
        }
        specs.push(ParticleSpec {
            a: p.a,
            b: p.b,
            position: [p.position[0], p.position[1], p.position[2]],
            axis: p.orientation,
            motion: match p.motion {
                shearflow_api::Motion::Free => Motion::Free,
                shearflow_api::Motion::FixedCenter => Motion::FixedCenter,
                shearflow_api::Motion::Fixed => Motion::Fixed,
            },
            density_ratio: p.density_ratio.unwrap_or(1.0),
        });
    }
    let scene = Scene {
        particles: specs,
        spacing: case.lagrangian_spacing,
        contact: WallContact::default(),
        kernel: match case.transfer_kernel {
            shearflow_api::TransferKernel::Trilinear => Kernel::Trilinear,
            shearflow_api::TransferKernel::Roma3 => Kernel::Roma3,
            shearflow_api::TransferKernel::Peskin4 => Kernel::Peskin4,
        },
    };
    let (grid, fluid, limits) = numerics(case);
    let sample_every = case.sample_every;
    let (dt, dt_choice, steps_per_sample) = match case.dt {
        TimeStep::Auto => {
            let dt_max = limits[0].dt_max * AUTO_SAFETY;
            let n = (sample_every / dt_max).ceil().max(1.0);
            (
                sample_every / n,
                DtChoice::Auto {
                    binding: limits[0].limit,
                    safety: AUTO_SAFETY,
                },
                n as u64,
            )
        }
        TimeStep::Fixed(dt) => {
            for l in limits
                .iter()
                .filter(|l| dt > l.dt_max && l.limit.is_stability())
            {
                problems.push(Problem::new(
                    "/numerics/dt",
                    format!(
                        "dt = {dt} exceeds the {} stability limit dt <= {:.4e} on this grid; use a smaller dt or dt = \"auto\"",
                        l.limit, l.dt_max
                    ),
                ));
            }
            (
                dt,
                DtChoice::Fixed,
                (sample_every / dt).round().max(1.0) as u64,
            )
        }
    };
    let total_steps = (case.t_end / dt - 1e-9).ceil().max(1.0) as u64;
    let model = ModelConfig {
        grid,
        fluid,
        initial: match case.initial_flow {
            shearflow_api::InitialFlow::Couette => SolverInitial::Couette,
            shearflow_api::InitialFlow::Rest => SolverInitial::Rest,
        },
        dt,
    };
    if let Err(e) = model.check() {
        for p in e.problems {
            problems.push(Problem::new("", p));
        }
    }
    let solver = match model.plan_scene(&scene) {
        Ok(p) => p,
        Err(e) => {
            for m in e.problems {
                problems.push(Problem::new("/particles", m));
            }
            model.plan()
        }
    };
    let need = solver.bytes() as u64;
    if need > resources.memory_bytes {
        problems.push(Problem::new(
            "/numerics/cells",
            format!(
                "the run needs {:.2} GiB but {:.2} GiB are available; use fewer cells",
                need as f64 / (1u64 << 30) as f64,
                resources.memory_bytes as f64 / (1u64 << 30) as f64
            ),
        ));
    }
    if !problems.is_empty() {
        return Err(problems);
    }
    Ok(RunPlan {
        case_hash: case.hash(),
        case: case.clone(),
        model,
        scene,
        dt_choice,
        warnings: warnings_of(case, &grid, &fluid, &limits),
        limits,
        total_steps,
        steps_per_sample,
        solver,
    })
}

/// The grid, the fluid and every time-step limit of a case, smallest first: the fluid's, and
/// the particle coupling's where the case has particles.
fn numerics(case: &ResolvedCase) -> (Grid, Fluid, Vec<StepLimit>) {
    let grid = Grid::new(case.nx as usize, case.ny as usize, case.nz as usize, case.h);
    let fluid = match case.fluid {
        ResolvedFluid::Newtonian => Fluid::newtonian(case.re),
        ResolvedFluid::OldroydB { de, eta_r } => Fluid {
            re: case.re,
            eta_r,
            polymer: Some(Polymer { de, alpha: 0.0 }),
        },
        ResolvedFluid::Giesekus { de, alpha, eta_r } => Fluid {
            re: case.re,
            eta_r,
            polymer: Some(Polymer { de, alpha }),
        },
    };
    let mut limits = step_limits(&grid, &fluid);
    if !case.particles.is_empty() {
        limits.push(coupling_limit(&grid, &fluid));
    }
    limits.sort_by(|a, b| a.dt_max.total_cmp(&b.dt_max));
    (grid, fluid, limits)
}

/// The warnings of a case's plan (the same as [`plan`] puts in [`RunPlan::warnings`]), without
/// planning the rest: for a case already planned, such as a stored run's.
pub fn plan_warnings(case: &ResolvedCase) -> Vec<PlanWarning> {
    let (grid, fluid, limits) = numerics(case);
    warnings_of(case, &grid, &fluid, &limits)
}

/// A warning for each accuracy limit that a fixed step exceeds; `auto` stays within them all.
fn warnings_of(
    case: &ResolvedCase,
    grid: &Grid,
    fluid: &Fluid,
    limits: &[StepLimit],
) -> Vec<PlanWarning> {
    let TimeStep::Fixed(dt) = case.dt else {
        return Vec::new();
    };
    limits
        .iter()
        .filter(|l| dt > l.dt_max && !l.limit.is_stability())
        .map(|l| match l.limit {
            Limit::ParticleCoupling => {
                let ratio = coupling_ratio(grid, fluid, dt);
                PlanWarning {
                    pointer: "/numerics/dt".into(),
                    limit: l.limit,
                    value: ratio,
                    bound: COUPLING_CRITICAL,
                    message: format!(
                        "dt = {dt} gives nu_s dt/h^2 = {} (nu_s = eta_r/Re = {}, h = 1/{}), above the particle-coupling accuracy bound nu_s dt/h^2 <= {COUPLING_CRITICAL} (dt <= {:.4e} here); it runs, but the direct-forcing coupling loses accuracy: the drift of Jeffery's orbit constant over one orbit of a centre-fixed spheroid at 32 cells (docs/verification.md) was {}; dt = \"auto\" takes half the bound",
                        short(ratio, 3),
                        short(fluid.eta_r / fluid.re, 4),
                        (1.0 / grid.h).round(),
                        l.dt_max,
                        coupling_accuracy(ratio),
                    ),
                }
            }
            other => PlanWarning {
                pointer: "/numerics/dt".into(),
                limit: other,
                value: dt,
                bound: l.dt_max,
                message: format!(
                    "dt = {dt} exceeds the {other} accuracy limit dt <= {:.4e}; it runs, with less accuracy",
                    l.dt_max
                ),
            },
        })
        .collect()
}

/// `x` with at most `decimals` decimals and no trailing zeros (`16.384`, `2`, `0.182`).
fn short(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}
