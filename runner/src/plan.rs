//! The plan of a run: a resolved case turned into a solver configuration, with every numerical
//! limit checked before anything is allocated.

use serde::{Deserialize, Serialize};
use shearflow_api::{
    MAX_PARTICLES, MAX_SAMPLES, MAX_STEPS, Problem, ResolvedCase, ResolvedFluid, TimeStep,
    intervals,
};
use shearflow_solver::params::{AUTO_SAFETY, InitialFlow as SolverInitial};
use shearflow_solver::particles::{
    ClosestOptions, Kernel, Motion, ParticleSpec, Placed, Proximity, Quaternion, RandomPlacement,
    Spheroid, WallContact, closest_points, place_random,
};
use shearflow_solver::{
    COUPLING_CRITICAL, ConformationArithmetic, Fluid, Grid, Limit, ModelConfig, Plan, Polymer,
    Scene, StepLimit, coupling_accuracy, coupling_limit, coupling_ratio, step_limits,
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
    /// number of steps reaches `t_end` (`sample_every` never changes it: samples are taken at
    /// the step nearest each multiple of `sample_every`).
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
    /// The case hash of the run this one continues (an extension, `POST
    /// /v1/runs/{id}/extend`): checkpoints written under it are accepted as well as this
    /// case's own. Never set by a case: the worker sets it from its grant, the server having
    /// checked that the two cases differ only in `t_end` with the step fixed to the other's
    /// (`ResolvedCase::extended`), so that the runs take the same steps up to the earlier end.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub continues: Option<String>,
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
    /// The measured error class of the case's numerics: the rows of docs/accuracy.md that
    /// apply to its grid, fluid and particles, quoted with their numbers.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub accuracy: Vec<String>,
    /// Steps to `t_end`.
    pub total_steps: u64,
    /// Samples the run writes, the one at t = 0 included: at step 0, at the step nearest each
    /// multiple of `sample_every` before `t_end` (every step where `sample_every < dt`) and at
    /// the last step ([`RunPlan::is_sample_step`]).
    pub samples: u64,
    /// Stages, fields, memory.
    pub solver: Plan,
}

/// When a periodic output is written: at step 0, at the step nearest each multiple of
/// `every` before `t_end` (every step where `every < dt`), and at the last step. `every` never
/// changes `dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    /// The interval in simulated time.
    pub every: f64,
    /// The time step.
    pub dt: f64,
    /// Steps to `t_end`.
    pub total_steps: u64,
    /// `t_end`.
    pub t_end: f64,
}

impl Schedule {
    /// The intervals: multiples of `every` up to the first at or after `t_end`.
    fn intervals(&self) -> u64 {
        intervals(self.t_end, self.every) as u64
    }

    /// The step of output `k` (`0..=intervals`): the step nearest `k · every`, and the last
    /// step for the last one.
    fn step(&self, k: u64) -> u64 {
        if k >= self.intervals() {
            return self.total_steps;
        }
        let step = (k as f64 * self.every / self.dt).round();
        (step as u64).min(self.total_steps)
    }

    /// Whether an output is due after `step`.
    pub fn is_due(&self, step: u64) -> bool {
        if step == 0 || step >= self.total_steps {
            return true;
        }
        // round(k r) = step needs |k - step / r| <= 1/2 / r: k is round(step / r), give or
        // take one for the rounding of the products.
        let k = (step as f64 * self.dt / self.every).round() as u64;
        (k.saturating_sub(1)..=k + 1).any(|k| self.step(k) == step)
    }

    /// The steps of the outputs, in order, each once (t = 0 included).
    pub fn steps(&self) -> impl Iterator<Item = u64> + '_ {
        let mut last = None;
        (0..=self.intervals()).filter_map(move |k| {
            let step = self.step(k);
            (last != Some(step)).then(|| {
                last = Some(step);
                step
            })
        })
    }

    /// How many outputs the run writes (t = 0 included).
    pub fn count(&self) -> u64 {
        self.steps().count() as u64
    }
}

/// One window of `[output] particle_windows` in steps: the samples at steps
/// `first..=last`, the steps nearest its bounds (the last step for a window that ends at
/// `t_end`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindowSteps {
    /// The window's start, as the case gives it.
    pub t_start: f64,
    /// The window's end, as the case gives it.
    pub t_end: f64,
    /// The step nearest `t_start`.
    pub first: u64,
    /// The step nearest `t_end` (the last step where `t_end` is the run's).
    pub last: u64,
    /// The sample steps in `first..=last`: the samples the window's statistics take (the
    /// planner refuses a window with none).
    pub samples: u64,
}

impl std::fmt::Display for WindowSteps {
    /// `t in [t_start, t_end]: steps first..=last, N samples`, as the plan prints it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "t in [{}, {}]: steps {}..={}, {} samples",
            self.t_start, self.t_end, self.first, self.last, self.samples
        )
    }
}

impl RunPlan {
    /// The windows of the suspension statistics (`[output] particle_windows`), in order.
    pub fn particle_windows(&self) -> Vec<WindowSteps> {
        let nearest = |t: f64| {
            if t >= self.case.t_end {
                self.total_steps
            } else {
                ((t / self.model.dt).round() as u64).min(self.total_steps)
            }
        };
        let mut windows: Vec<WindowSteps> = self
            .case
            .output
            .particle_windows
            .iter()
            .map(|&[t_start, t_end]| WindowSteps {
                t_start,
                t_end,
                first: nearest(t_start),
                last: nearest(t_end),
                samples: 0,
            })
            .collect();
        let mut w = 0;
        for step in self.sample_schedule().steps() {
            while w < windows.len() && windows[w].last < step {
                w += 1;
            }
            // windows may touch: a step can be the last of one and the first of the next
            for window in windows.iter_mut().skip(w) {
                if window.first > step {
                    break;
                }
                window.samples += 1;
            }
            if w == windows.len() {
                break;
            }
        }
        windows
    }

    /// A problem for each window that holds no sample step.
    fn windows_without_samples(&self) -> Vec<Problem> {
        self.particle_windows()
            .iter()
            .enumerate()
            .filter(|(_, window)| window.samples == 0)
            .map(|(n, window)| {
                Problem::new(
                    format!("/output/particle_windows/{n}"),
                    format!(
                        "window [{}, {}] holds no sample (samples every {} in t); widen it or sample more often",
                        window.t_start, window.t_end, self.case.sample_every
                    ),
                )
            })
            .collect()
    }

    /// When samples are taken.
    pub fn sample_schedule(&self) -> Schedule {
        self.schedule(self.case.sample_every)
    }

    /// When field snapshots are written (`[output] fields_every`), if at all.
    pub fn fields_schedule(&self) -> Option<Schedule> {
        self.case.output.fields_every.map(|e| self.schedule(e))
    }

    /// When profiles are written (`[output] profiles_every`), if at all.
    pub fn profiles_schedule(&self) -> Option<Schedule> {
        self.case.output.profiles_every.map(|e| self.schedule(e))
    }

    fn schedule(&self, every: f64) -> Schedule {
        Schedule {
            every,
            dt: self.model.dt,
            total_steps: self.total_steps,
            t_end: self.case.t_end,
        }
    }

    /// Whether the run writes a sample after `step`: the step nearest a multiple of
    /// `sample_every`, or the last step. `sample_every` never changes `dt`.
    pub fn is_sample_step(&self, step: u64) -> bool {
        self.sample_schedule().is_due(step)
    }

    /// How many samples the run writes (t = 0 included).
    fn count_samples(&self) -> u64 {
        self.sample_schedule().count()
    }

    /// The line of [`RunPlan::describe`] that says when samples are taken.
    fn sampling(&self) -> String {
        let (every, dt) = (self.case.sample_every, self.model.dt);
        let ratio = every / dt;
        let spacing = if ratio < 1.0 {
            format!("sample_every = {every} is shorter than dt: a sample after every step")
        } else if (ratio - ratio.round()).abs() <= 1e-9 * ratio {
            format!(
                "a sample every {} steps (sample_every = {every})",
                ratio.round()
            )
        } else {
            format!(
                "a sample at the step nearest each multiple of sample_every = {every} (every {} or {} steps; dt does not divide it)",
                ratio.floor(),
                ratio.ceil()
            )
        };
        format!("{} samples, {spacing}", self.samples)
    }

    /// Every particle's semi-minor axis b with the pointer the case gives it at: each explicit
    /// particle (`/particles/{n}/b`), then the random ones once (`/random_particles/b`).
    pub(crate) fn semi_minor_axes(&self) -> Vec<(String, f64)> {
        let explicit = (self.case.particles.iter().enumerate())
            .map(|(n, p)| (format!("/particles/{n}/b"), p.b));
        let random =
            (self.case.random_particles.iter()).map(|r| ("/random_particles/b".to_string(), r.b));
        explicit.chain(random).collect()
    }

    /// Particles too coarse for their measured orientation dynamics to be qualitatively right
    /// (printed by [`RunPlan::describe`]): a semi-minor axis below two cells in any fluid, and
    /// below [`FIG3_RESOLVED_B_CELLS`](crate::accuracy::FIG3_RESOLVED_B_CELLS) in an elastic
    /// one, where the Fig. 3 orientation's first swing differs from 128 cells' by 0.24–0.44 in
    /// |p_z| (docs/accuracy.md).
    pub fn resolution_warnings(&self) -> Vec<String> {
        let sizes = self.semi_minor_axes();
        let h = self.case.h;
        let ly = self.case.domain.ly;
        let unresolved = sizes.iter().filter(|(_, b)| b / h < 2.0).map(|(pointer, b)| {
            format!(
                "{pointer}: b = {b} spans {:.2} cells; below 2 cells the orientation dynamics is not resolved: with the paper's spheroid, b = 1.33 h (32 cells) locks the Fig. 3 cases into lattice orientations (steady |p_z| = 0.991 or 0.94 at every elastic De, docs/validation.md) and b = 1.67 h (40 cells) makes the Jeffery tumbling period 16 % short (docs/verification.md); use at least {} cells for orientations",
                b / h,
                (2.0 * ly / b).ceil()
            )
        });
        let elastic = !matches!(self.case.fluid, ResolvedFluid::Newtonian);
        let fig3 = crate::accuracy::FIG3_RESOLVED_B_CELLS;
        let coarse = sizes
            .iter()
            .filter(|(_, b)| elastic && (2.0..fig3).contains(&(b / h)))
            .map(|(pointer, b)| {
                format!(
                    "{pointer}: b = {b} spans {:.2} cells; in an elastic fluid the orientation needs more: with the paper's spheroid, 48 and 64 cells (b = 2 h and 2.67 h) get the first swing of the Fig. 3 cases qualitatively wrong (|p_z(t)| over t <= 30 differs from 128 cells, the paper's grid, by up to 0.24-0.44, docs/accuracy.md), where 96 cells (b = 4 h) is within 0.06; use at least {} cells for elastic orientations",
                    b / h,
                    (fig3 * ly / b).ceil()
                )
            });
        unresolved.chain(coarse).collect()
    }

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
                let most = safety * self.limits[0].dt_max;
                let fit = if dt < most {
                    format!(
                        ", {:.2} % shorter so that {} steps reach t_end",
                        100.0 * (1.0 - dt / most),
                        self.total_steps
                    )
                } else {
                    String::new()
                };
                s += &format!("  dt = {dt:.4e} (auto: {safety} x the {binding} limit{fit})\n")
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
        for w in self.resolution_warnings() {
            s += &format!("  warning: {w}\n");
        }
        for a in &self.accuracy {
            s += &format!("  accuracy: {a}\n");
        }
        s += &format!(
            "  steps: {} to t_end = {}; {}\n",
            self.total_steps,
            c.t_end,
            self.sampling()
        );
        if let Some(f) = self.fields_schedule() {
            let each = crate::output::snapshot_bytes(
                g.nx as u64 * g.ny as u64 * g.nz as u64,
                self.model.fluid.polymer.is_some(),
                !self.scene.particles.is_empty(),
            );
            let n = f.count();
            s += &format!(
                "  field snapshots: {n} (fields_every = {}) into {}/, {:.1} MiB each, {:.1} MiB in all\n",
                f.every,
                crate::output::FIELDS_DIR,
                each as f64 / 1048576.0,
                (n * each) as f64 / 1048576.0
            );
        }
        if let Some(p) = self.profiles_schedule() {
            s += &format!(
                "  profiles: {} blocks of {} rows (profiles_every = {}) into {}\n",
                p.count(),
                g.ny,
                p.every,
                crate::output::PROFILES_NAME
            );
        }
        let windows = self.particle_windows();
        if !windows.is_empty() {
            s += &format!(
                "  particle windows: {} (phi_bins = {}) into {}, {}, {}\n",
                windows.len(),
                c.output.phi_bins.unwrap_or(g.ny as u32),
                crate::ALPHA_PDF_NAME,
                crate::PHI_PROFILE_NAME,
                crate::WINDOW_PARTICLES_NAME
            );
            for (n, w) in windows.iter().enumerate() {
                s += &format!("    - window {n}: {w}\n");
            }
        }
        s += "  stages:\n";
        for st in &self.solver.stages {
            s += &format!("    - {}\n", st.description);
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

/// The message of a case with more particles than the solver runs (validation's).
fn too_many_particles(count: usize) -> String {
    format!(
        "{count} particles: a case holds at most {MAX_PARTICLES} particles, explicit and random together"
    )
}

/// The problems of explicit particles that overlap each other at `t = 0` (periodic images in
/// x and z included; Lin & Han's closest points, a pair that touches within their tolerance
/// counts as apart): one per pair, at the later particle.
fn overlapping_particles(case: &ResolvedCase, specs: &[ParticleSpec]) -> Vec<Problem> {
    let placed: Vec<Option<Placed>> = specs
        .iter()
        .map(|p| {
            Some(Placed {
                shape: Spheroid::new(p.a, p.b).ok()?,
                centre: p.position,
                orientation: Quaternion::from_axis(p.axis)?,
            })
        })
        .collect();
    let (lx, lz) = (case.domain.lx, case.domain.lz);
    let mut problems = Vec::new();
    for (j, q) in placed.iter().enumerate() {
        let Some(q) = q else { continue };
        for (i, p) in placed[..j].iter().enumerate() {
            let Some(p) = p else { continue };
            let overlaps = [-1.0, 0.0, 1.0].into_iter().any(|sx| {
                [-1.0, 0.0, 1.0].into_iter().any(|sz| {
                    let image = Placed {
                        centre: [q.centre[0] + sx * lx, q.centre[1], q.centre[2] + sz * lz],
                        ..*q
                    };
                    !matches!(
                        closest_points(p, &image, None, &ClosestOptions::default()),
                        Ok(Proximity::Separated(_))
                    )
                })
            });
            if overlaps {
                problems.push(Problem::new(
                    format!("/particles/{j}"),
                    format!(
                        "particle {j} overlaps particle {i} at t = 0 (periodic images in x and z included); move them apart"
                    ),
                ));
            }
        }
    }
    problems
}

/// The `[random_particles]` of a case, placed around its explicit particles `explicit` with
/// the wall contact's activation gap `d_c` (solver `particles::placement`): free, neutrally
/// buoyant, reproducible from the seed.
fn place(
    case: &ResolvedCase,
    explicit: &[ParticleSpec],
) -> Result<Vec<ParticleSpec>, shearflow_solver::particles::PlacementError> {
    let Some(r) = case.random_particles else {
        return Ok(Vec::new());
    };
    let d = &case.domain;
    let gap = WallContact::default().activation_cells * case.h;
    let existing: Vec<Placed> = explicit
        .iter()
        .filter_map(|p| {
            Some(Placed {
                shape: Spheroid::new(p.a, p.b).ok()?,
                centre: p.position,
                orientation: Quaternion::from_axis(p.axis)?,
            })
        })
        .collect();
    let request = RandomPlacement {
        count: r.count as usize,
        a: r.a,
        b: r.b,
        seed: r.seed,
        gap,
    };
    Ok(place_random([d.lx, d.ly, d.lz], &existing, &request)?
        .into_iter()
        .map(|p| ParticleSpec {
            a: r.a,
            b: r.b,
            position: p.position,
            axis: p.axis,
            motion: Motion::Free,
            density_ratio: 1.0,
        })
        .collect())
}

/// Plans a run of a validated case, or lists every reason it cannot run here.
pub fn plan(case: &ResolvedCase, resources: &Resources) -> Result<RunPlan, Vec<Problem>> {
    plan_with(case, Some(resources))
}

/// Plans a run of a validated case checking every limit that does not depend on a machine
/// (everything but memory), or lists every reason it cannot run anywhere: what the service
/// checks at submit. [`RunPlan::memory_bytes`] is what it needs; [`RunPlan::check_memory`]
/// is the check a worker makes against its own memory before it allocates.
pub fn plan_portable(case: &ResolvedCase) -> Result<RunPlan, Vec<Problem>> {
    plan_with(case, None)
}

/// The problem of a run that needs `need` bytes where `available` are.
fn memory_problem(need: u64, available: u64) -> Problem {
    Problem::new(
        "/numerics/cells",
        format!(
            "the run needs {:.2} GiB but {:.2} GiB are available; use fewer cells",
            need as f64 / (1u64 << 30) as f64,
            available as f64 / (1u64 << 30) as f64
        ),
    )
}

impl RunPlan {
    /// The memory the run needs, in bytes: its fields and solver buffers.
    pub fn memory_bytes(&self) -> u64 {
        self.solver.bytes() as u64
    }

    /// Whether the run fits `resources`: the one check of [`plan`] that
    /// [`plan_portable`] leaves out.
    pub fn check_memory(&self, resources: &Resources) -> Result<(), Problem> {
        let need = self.memory_bytes();
        if need > resources.memory_bytes {
            Err(memory_problem(need, resources.memory_bytes))
        } else {
            Ok(())
        }
    }
}

fn plan_with(case: &ResolvedCase, resources: Option<&Resources>) -> Result<RunPlan, Vec<Problem>> {
    let mut problems = Vec::new();
    // validation refuses these already (shearflow_api::MAX_PARTICLES); kept for a resolved case
    // built by hand
    let random_count = case.random_particles.map_or(0, |r| r.count as usize);
    let count = case.particles.len() + random_count;
    if count > MAX_PARTICLES {
        problems.push(Problem::new(
            if random_count > 0 {
                "/random_particles/count"
            } else {
                "/particles"
            },
            too_many_particles(count),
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
    problems.extend(overlapping_particles(case, &specs));
    if let Some(r) = &case.random_particles {
        let cells = r.b / case.h;
        if cells < MIN_CELLS_PER_SEMI_MINOR_AXIS {
            problems.push(Problem::new(
                "/random_particles/b",
                format!(
                    "b = {} is {cells:.2} cells on this grid; the solver needs at least {MIN_CELLS_PER_SEMI_MINOR_AXIS} cell per semi-minor axis; use at least {} cells",
                    r.b,
                    (MIN_CELLS_PER_SEMI_MINOR_AXIS * case.domain.ly / r.b).ceil()
                ),
            ));
        }
        // placed only when the case can run: the placement of many particles is work
        if count <= MAX_PARTICLES {
            match place(case, &specs) {
                Ok(placed) => specs.extend(placed),
                Err(e) => problems.push(Problem::new("/random_particles", e.to_string())),
            }
        }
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
    let (dt, dt_choice) = match case.dt {
        // The largest step that reaches t_end in whole steps: at most the binding limit times
        // the safety factor (shorter only by the rounding of t_end / step, never by sampling).
        TimeStep::Auto => (
            case.t_end / intervals(case.t_end, limits[0].dt_max * AUTO_SAFETY),
            DtChoice::Auto {
                binding: limits[0].limit,
                safety: AUTO_SAFETY,
            },
        ),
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
            (dt, DtChoice::Fixed)
        }
    };
    // Counted in f64 first: a step count beyond u64 (dt = 1e-300) must be refused, not cast.
    let steps = intervals(case.t_end, dt);
    if steps > MAX_STEPS as f64 {
        let (pointer, what) = match &dt_choice {
            DtChoice::Auto { binding, safety } => (
                "/run/t_end",
                format!("dt = \"auto\" is {dt:.4e} here ({safety} x the {binding} limit)"),
            ),
            DtChoice::Fixed => ("/numerics/dt", format!("dt = {dt}")),
        };
        problems.push(Problem::new(
            pointer,
            format!(
                "{what}: t_end = {} takes {steps:.0} steps, more than the {MAX_STEPS} allowed; use t_end <= {:.4e} or a coarser grid",
                case.t_end,
                MAX_STEPS as f64 * dt
            ),
        ));
    }
    // `checkpoint_every` is rounded up to whole steps, so validation's limit on
    // `t_end / checkpoint_every` bounds the checkpoints of every plan.
    let total_steps = (steps <= MAX_STEPS as f64).then_some(steps as u64);
    let model = ModelConfig {
        grid,
        fluid,
        initial: match case.initial_flow {
            shearflow_api::InitialFlow::Couette => SolverInitial::Couette,
            shearflow_api::InitialFlow::Rest => SolverInitial::Rest,
        },
        dt,
        conformation: match case.conformation_arithmetic {
            shearflow_api::ConformationArithmetic::F64 => ConformationArithmetic::F64,
            shearflow_api::ConformationArithmetic::F32 => ConformationArithmetic::F32,
        },
        formulation: match case.formulation {
            shearflow_api::Formulation::Conformation => shearflow_solver::Formulation::Conformation,
            shearflow_api::Formulation::Log => shearflow_solver::Formulation::Log,
        },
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
    if let Some(resources) = resources.filter(|r| need > r.memory_bytes) {
        problems.push(memory_problem(need, resources.memory_bytes));
    }
    let (true, Some(total_steps)) = (problems.is_empty(), total_steps) else {
        return Err(problems);
    };
    let plan = RunPlan {
        case_hash: case.hash(),
        continues: None,
        case: case.clone(),
        model,
        scene,
        dt_choice,
        warnings: warnings_of(case, &grid, &fluid, &limits),
        accuracy: crate::accuracy::error_class(case),
        limits,
        total_steps,
        samples: 0,
        solver,
    }
    .with_sample_count();
    let empty = plan.windows_without_samples();
    if empty.is_empty() {
        Ok(plan)
    } else {
        Err(empty)
    }
}

impl RunPlan {
    fn with_sample_count(mut self) -> Self {
        self.samples = self.count_samples();
        debug_assert!(
            self.samples <= MAX_SAMPLES + 1,
            "validation bounds the samples"
        );
        self
    }
}

/// `checkpoint_every` as a whole number of steps of `dt`, rounded up (a ratio within 1e-9 above
/// a whole number counts as it), at least 1: never more checkpoints than
/// `t_end / checkpoint_every`, which validation bounds by `shearflow_api::MAX_CHECKPOINTS`.
pub(crate) fn checkpoint_every_steps(checkpoint_every: f64, dt: f64) -> u64 {
    let steps = (checkpoint_every / dt - 1e-9).ceil();
    if steps.is_finite() && steps >= 1.0 {
        steps as u64
    } else {
        1
    }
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
    if !case.particles.is_empty() || case.random_particles.is_some() {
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
pub(crate) fn short(x: f64, decimals: usize) -> String {
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_portable_plan_leaves_only_memory_to_the_machine() {
        let case = shearflow_api::Case::from_json_str(
            r#"{"domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},
                "fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},
                "numerics":{"cells":8},"run":{"t_end":1.0,"sample_every":0.1}}"#,
        )
        .unwrap()
        .validate()
        .unwrap();
        let portable = plan_portable(&case).unwrap();
        let need = portable.memory_bytes();
        assert!(need > 0);
        let ample = Resources { memory_bytes: need };
        let scarce = Resources {
            memory_bytes: need - 1,
        };
        assert_eq!(plan(&case, &ample).unwrap().memory_bytes(), need);
        assert_eq!(portable.check_memory(&ample), Ok(()));
        // The same problem whichever way it is found.
        let problem = portable.check_memory(&scarce).unwrap_err();
        assert_eq!(plan(&case, &scarce).unwrap_err(), vec![problem.clone()]);
        assert_eq!(problem.pointer, "/numerics/cells");
        assert!(problem.message.contains("GiB are available"), "{problem:?}");
    }
}
