//! The model: state, workspace and the time step, whose stages and their order are the table
//! of [`crate::stages`] (solver.md §2.3).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::conformation::{self, Conf, ConfLayout};
use crate::diagnostics::{self, Sample};
use crate::error::{ConfigError, Divergence, SolverError};
use crate::grid::{Grid, inc};
use crate::logconf;
use crate::momentum::{self, Coefficients, Velocity};
use crate::params::{
    ConformationArithmetic, Fluid, Formulation, InitialFlow, ModelConfig, Polymer, WALL_SPEED,
};
use crate::particles::{
    GeometryError, Kernel, Motion, PairState, ParticleSample, ParticleSpec, ParticleState,
    Particles, Spheroid, WallContact,
};
use crate::real::narrow_into;
use crate::rows::{RowScratch, row};
use crate::spectral::{Operator, SpectralSolver, YBoundary};
use crate::stages::{self, STAGE_COUNT, Stage};

/// Prognostic state: what a checkpoint holds, exactly (everything else is rebuilt).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// x-velocity on x-faces.
    pub u: Vec<f64>,
    /// y-velocity on y-faces (`ny + 1` planes; the wall planes hold 0).
    pub v: Vec<f64>,
    /// z-velocity on z-faces.
    pub w: Vec<f64>,
    /// Pressure `pⁿ⁻½` at cell centres.
    pub p: Vec<f64>,
    /// `C = B − I`, in the layout [`ConfLayout::of`] the grid (padded planes, see
    /// [`crate::conformation`]); `None` for a Newtonian fluid. The one buffer the polymer
    /// stress is read from (momentum, diagnostics, health check, outputs) in either
    /// formulation: prognostic in the conformation form, recovered from [`State::log_conf`]
    /// after every update in the log form.
    pub conf: Option<Vec<f64>>,
    /// `Ψ = log B` in the same layout: the prognostic field of the log formulation
    /// ([`crate::Formulation::Log`], [`crate::logconf`]); `None` otherwise.
    #[serde(default)]
    pub log_conf: Option<Vec<f64>>,
    /// `Gⁿ⁻¹` of the three components (AB2); `None` before the first step.
    pub g_prev: Option<[Vec<f64>; 3]>,
    /// Steps taken.
    pub step: u64,
    /// Particles (empty without): centre, orientation, `Uⁿ⁺¹` and `Uⁿ`, multipliers and the
    /// wall-contact springs of each.
    #[serde(default)]
    pub particles: Vec<ParticleState>,
    /// The contact history of each candidate pair of the last step (tangential spring, normal,
    /// Lin–Han warm start), sorted by key; empty with fewer than two particles.
    #[serde(default)]
    pub pairs: Vec<PairState>,
}

/// The particles of a scene and how they are resolved; empty for a fluid-only model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Particles at `t = 0`.
    pub particles: Vec<ParticleSpec>,
    /// Lagrangian node spacing in units of h.
    pub spacing: f64,
    /// Wall contact model.
    pub contact: WallContact,
    /// The regularised delta function of interpolation and spreading (the paper's trilinear
    /// one unless the case names another).
    #[serde(default)]
    pub kernel: Kernel,
}

/// The buffers of the `f32` conformation arithmetic ([`ConformationArithmetic::F32`]):
/// `f32` copies of `Cⁿ` and `Cⁿ⁺¹` (the update writes the next step's copy as it writes
/// `Cⁿ⁺¹`) and of the velocity, and `f32` scratch rows.
#[derive(Debug)]
struct F32Work {
    conf: [Vec<f32>; 2],
    vel: [Vec<f32>; 3],
    rows: RowScratch<f32>,
    /// Whether `conf[0]` is `Cⁿ` rounded: false until the first update, and after any change
    /// of the state from outside ([`Model::state_mut`]); it is then rounded from `Cⁿ` again,
    /// which gives the same bits the update would have written (so a resumed run continues
    /// bit for bit).
    valid: bool,
}

impl F32Work {
    fn new(grid: &Grid) -> Self {
        let n = grid.cell_len();
        let len = ConfLayout::of(grid).field_len();
        Self {
            conf: [vec![0.0; len], vec![0.0; len]],
            vel: [vec![0.0; n], vec![0.0; grid.v_len()], vec![0.0; n]],
            rows: RowScratch::new(conformation::scratch_len(grid)),
            valid: false,
        }
    }

    /// Bytes of a grid's buffers, as [`F32Work::new`] allocates them.
    fn estimate_bytes(grid: &Grid) -> usize {
        let n = grid.cell_len();
        let threads = rayon::current_num_threads().max(1);
        let conf = 2 * ConfLayout::of(grid).field_len();
        4 * (conf + 2 * n + grid.v_len() + threads * conformation::scratch_len(grid))
    }

    fn bytes(&self) -> usize {
        let len = self
            .conf
            .iter()
            .chain(&self.vel)
            .map(Vec::len)
            .sum::<usize>();
        4 * len + self.rows.bytes()
    }

    /// [`conformation::advance`] in `f32` arithmetic: `old` (`Cⁿ`) into `new`.
    fn advance(
        &mut self,
        grid: &Grid,
        polymer: &Polymer,
        dt: f64,
        vel: [&[f64]; 3],
        old: &[f64],
        new: &mut [f64],
    ) {
        if !self.valid {
            narrow_into(&mut self.conf[0], old);
        }
        for (copy, v) in self.vel.iter_mut().zip(vel) {
            narrow_into(copy, v);
        }
        let [c32, next32] = &mut self.conf;
        let [u, v, w] = &self.vel;
        let input = conformation::Inputs {
            vel: [u, v, w],
            conf: c32,
        };
        conformation::advance(
            grid,
            polymer,
            dt,
            input,
            old,
            (new, Some(next32)),
            &self.rows,
        );
        self.conf.swap(0, 1);
        self.valid = true;
    }
}

/// Particle scratch: the particles' own buffers and the spread multiplier `f_E`.
#[derive(Debug)]
struct ParticleWork {
    particles: Particles,
    forcing: [Vec<f64>; 3],
    /// The x-rows of each component of `forcing` that the last spread wrote to
    /// ([`Particles::spread_rows`]); `forcing` is zero on every other row.
    rows: [Vec<usize>; 3],
}

/// Scratch rebuilt on construction (and on restore).
#[derive(Debug)]
struct Workspace {
    g: [Vec<f64>; 3],
    rhs: [Vec<f64>; 3],
    phi: Vec<f64>,
    conf_new: Option<Vec<f64>>,
    f32: Option<F32Work>,
    /// The log form's kept decompositions ([`logconf::LogWork`]).
    log: Option<logconf::LogWork>,
    spectral: SpectralSolver,
    rows: RowScratch,
    particles: Option<ParticleWork>,
}

/// One field of the plan: name and number of `f64` values.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldInfo {
    /// Field name.
    pub name: String,
    /// Values held.
    pub values: usize,
}

/// One stage of a plan: which stage of [`crate::STAGES`] runs, and what it does in this model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedStage {
    /// The stage.
    pub stage: Stage,
    /// Its description, completed by what this model and scene add (fluid terms, particle
    /// counts, kernel, contact sub-steps).
    pub description: String,
}

/// What a model computes and holds, printed at the start of a run and recorded in provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Constitutive model.
    pub model: String,
    /// The stages of one step that run, in order: exactly those [`Model::step`] runs.
    pub stages: Vec<PlannedStage>,
    /// Allocated fields.
    pub fields: Vec<FieldInfo>,
    /// Bytes of the field arrays.
    pub field_bytes: usize,
    /// Bytes of the spectral solver's buffers (and the particles' node buffers).
    pub solver_bytes: usize,
    /// Lagrangian nodes of each particle (empty without particles).
    #[serde(default)]
    pub particle_nodes: Vec<usize>,
}

/// The stages a model of `cfg` and `scene` runs, with what each does there; `nodes` are the
/// Lagrangian nodes of each particle.
fn planned_stages(cfg: &ModelConfig, scene: &Scene, nodes: &[usize]) -> Vec<PlannedStage> {
    let has = |m: Motion| scene.particles.iter().any(|p| p.motion == m);
    let kinds = |free: &'static str, center: &'static str, fixed: &'static str| {
        [
            (Motion::Free, free),
            (Motion::FixedCenter, center),
            (Motion::Fixed, fixed),
        ]
        .into_iter()
        .filter(|(m, _)| has(*m))
        .map(|(_, s)| s)
        .collect::<Vec<_>>()
        .join("; ")
    };
    stages::selected(cfg.fluid.polymer.is_some(), scene)
        .into_iter()
        .map(|stage| {
            let detail = match stage {
                Stage::Spread => format!(
                    "{} particle(s), {} Lagrangian nodes ({} kernel, {} points per node and component)",
                    scene.particles.len(),
                    nodes.iter().sum::<usize>(),
                    scene.kernel,
                    scene.kernel.points()
                ),
                Stage::Explicit => match cfg.fluid.polymer {
                    None => "advection".into(),
                    Some(_) => "advection, polymer stress divergence".into(),
                },
                Stage::Conformation => {
                    let term = match cfg.fluid.polymer {
                        Some(p) if p.alpha == 0.0 => "Oldroyd-B: no quadratic term".into(),
                        Some(p) => format!("Giesekus term, alpha = {}", p.alpha),
                        None => String::new(),
                    };
                    if uses_log(cfg) {
                        format!(
                            "{term}; log-conformation: Psi = log B transported by the same MUSCL scheme, deformation explicit in the eigenbasis of B, relaxation exact per eigenvalue, C = exp(Psi) - I recovered for the stress"
                        )
                    } else if uses_f32(cfg) {
                        format!(
                            "{term}; f32 arithmetic (fluxes, velocity gradient and rate in f32, C accumulated and kept in f64)"
                        )
                    } else {
                        term
                    }
                }
                Stage::RigidProjection | Stage::Correction => kinds(
                    "free: translation and rotation",
                    "fixed-center: rotation only, no translation",
                    "fixed: no motion",
                ),
                Stage::PairSearch => {
                    let d_c = scene.contact.activation_cells * cfg.grid.h;
                    format!(
                        "{} particles, reach a_i + a_j + 2 d_c (d_c = {d_c:.4e}) + the step's travel",
                        scene.particles.len()
                    )
                }
                Stage::Contact => {
                    let c = &scene.contact;
                    let substep = scene
                        .particles
                        .iter()
                        .filter(|p| p.motion == Motion::Free)
                        .filter_map(|p| {
                            let shape = Spheroid::new(p.a, p.b).ok()?;
                            Some(c.substep_max(&shape, p.density_ratio, cfg.grid.h))
                        })
                        .fold(f64::INFINITY, f64::min);
                    let pairs = if stages::Needs::Pairs.met(cfg.fluid.polymer.is_some(), scene) {
                        format!(
                            "; pairs: mu = {}, Lin-Han closest points, sub-steps shortened to the dampers of each cluster",
                            c.pair_friction
                        )
                    } else {
                        String::new()
                    };
                    format!(
                        "walls: mu = {}; at least {} sub-steps per step, each <= {substep:.2e}{pairs}",
                        c.friction, c.substeps
                    )
                }
                Stage::Kinematics => kinds(
                    "free: centre and quaternion",
                    "fixed-center: quaternion only",
                    "fixed: held, the quaternion renormalised",
                ),
                Stage::Helmholtz | Stage::Pressure | Stage::Projection => String::new(),
            };
            let base = stage.info().description;
            PlannedStage {
                stage,
                description: if detail.is_empty() {
                    base.into()
                } else {
                    format!("{base}: {detail}")
                },
            }
        })
        .collect()
}

impl Plan {
    fn new(cfg: &ModelConfig, fields: Vec<(&str, usize)>, solver_bytes: usize) -> Self {
        let fields: Vec<FieldInfo> = fields
            .into_iter()
            .map(|(name, values)| FieldInfo {
                name: name.into(),
                values,
            })
            .collect();
        Self {
            model: cfg.fluid.model_name().into(),
            stages: planned_stages(cfg, &Scene::default(), &[]),
            field_bytes: fields.iter().map(|f| f.values * 8).sum(),
            fields,
            solver_bytes,
            particle_nodes: Vec::new(),
        }
    }

    /// Adds the particle stages and buffers of a scene (nothing for an empty one).
    fn add_particles(
        &mut self,
        cfg: &ModelConfig,
        scene: &Scene,
        nodes: Vec<usize>,
        forcing_values: usize,
    ) {
        if scene.particles.is_empty() {
            return;
        }
        self.stages = planned_stages(cfg, scene, &nodes);
        self.fields.push(FieldInfo {
            name: "particle forcing f_E (3 components)".into(),
            values: forcing_values,
        });
        self.field_bytes += forcing_values * 8;
        self.solver_bytes += Particles::estimate_bytes(&nodes, scene.kernel);
        self.particle_nodes = nodes;
    }

    /// The stages that run, in order.
    pub fn stage_list(&self) -> Vec<Stage> {
        self.stages.iter().map(|s| s.stage).collect()
    }

    /// Whether `stage` runs.
    pub fn runs(&self, stage: Stage) -> bool {
        self.stages.iter().any(|s| s.stage == stage)
    }

    /// Total bytes.
    pub fn bytes(&self) -> usize {
        self.field_bytes + self.solver_bytes
    }
}

/// The fluid model on its grid.
#[derive(Debug)]
pub struct Model {
    cfg: ModelConfig,
    scene: Scene,
    state: State,
    ws: Workspace,
    /// The stages of [`crate::STAGES`] this model runs, in order.
    stages: Vec<Stage>,
    profile: Option<StageTimes>,
}

/// Accumulated wall time per stage, in seconds, indexed by [`Stage::index`] (the order of
/// [`crate::STAGES`]; zero for a stage the model does not run).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Seconds per stage.
    pub seconds: [f64; STAGE_COUNT],
    /// Times each stage ran.
    pub runs: [u64; STAGE_COUNT],
    /// Steps timed.
    pub steps: u64,
}

impl StageTimes {
    /// Seconds spent in `stage`.
    pub fn get(&self, stage: Stage) -> f64 {
        self.seconds[stage.index()]
    }
}

/// Steps at the start of a run that treat the viscous term by backward Euler (Rannacher).
pub const STARTUP_IMPLICIT_STEPS: u64 = 4;

/// Scratch values per thread for the row-wise kernels (only the conformation update uses them).
fn row_scratch_len(grid: &Grid) -> usize {
    conformation::scratch_len(grid)
}

/// Whether a model of `cfg` runs the `f32` conformation arithmetic (a polymer and
/// [`ConformationArithmetic::F32`]).
fn uses_f32(cfg: &ModelConfig) -> bool {
    cfg.fluid.polymer.is_some() && cfg.conformation == ConformationArithmetic::F32
}

/// Whether a model of `cfg` solves for `Ψ = log B` (a polymer and [`Formulation::Log`]).
fn uses_log(cfg: &ModelConfig) -> bool {
    cfg.fluid.polymer.is_some() && cfg.formulation == Formulation::Log
}

/// The plan's name of the log-conformation field.
const LOG_FIELD: &str = "log-conformation Psi = log B (6 components)";

/// Minimum cells between the walls: the wall stencils need two interior rows.
pub const MIN_CELLS_Y: usize = 4;

impl ModelConfig {
    /// The plan of a model with this configuration, computed without allocating it.
    pub fn plan(&self) -> Plan {
        let g = &self.grid;
        let (n, nv) = (g.cell_len(), g.v_len());
        let mut fields = vec![("u", n), ("v", nv), ("w", n), ("p", n)];
        let conf = ConfLayout::of(g).field_len();
        if self.fluid.polymer.is_some() {
            fields.push(("conformation C = B - I (6 components)", conf));
        }
        if uses_log(self) {
            fields.push((LOG_FIELD, conf));
        }
        fields.push(("explicit terms G previous (3 components)", 2 * n + nv));
        fields.push(("explicit terms G (3 components)", 2 * n + nv));
        fields.push(("Helmholtz right-hand sides (3 components)", 2 * n + nv));
        fields.push(("pressure correction phi", n));
        if self.fluid.polymer.is_some() {
            fields.push(("conformation next step (6 components)", conf));
        }
        Plan::new(
            self,
            fields,
            SpectralSolver::estimate_bytes(g.nx, g.ny, g.nz)
                + rayon::current_num_threads().max(1) * row_scratch_len(g) * 8
                + if uses_f32(self) {
                    F32Work::estimate_bytes(g)
                } else {
                    0
                }
                + if uses_log(self) {
                    logconf::LogWork::estimate_bytes(g)
                } else {
                    0
                },
        )
    }

    /// The plan of a model of this configuration and scene, computed without allocating it.
    pub fn plan_scene(&self, scene: &Scene) -> Result<Plan, ConfigError> {
        let mut plan = self.plan();
        if !scene.particles.is_empty() {
            let mut nodes = Vec::new();
            for p in &scene.particles {
                let n = Spheroid::new(p.a, p.b)
                    .and_then(|s| s.nodes(scene.spacing * self.grid.h))
                    .map_err(|e| ConfigError {
                        problems: vec![e.to_string()],
                    })?;
                nodes.push(n.len());
            }
            let g = &self.grid;
            plan.add_particles(self, scene, nodes, 2 * g.cell_len() + g.v_len());
        }
        Ok(plan)
    }

    /// Checks the invariants the numerics rely on; lists every problem.
    pub fn check(&self) -> Result<(), ConfigError> {
        let mut problems = Vec::new();
        let g = &self.grid;
        if g.ny < MIN_CELLS_Y {
            problems.push(format!(
                "ny = {} < {MIN_CELLS_Y} cells between the walls",
                g.ny
            ));
        }
        if g.nx < 1 || g.nz < 1 {
            problems.push("nx and nz must be at least 1".into());
        }
        if !(g.h.is_finite() && g.h > 0.0) {
            problems.push(format!("h = {} must be positive", g.h));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            problems.push(format!("dt = {} must be positive", self.dt));
        }
        let f = &self.fluid;
        if !(f.re.is_finite() && f.re > 0.0) {
            problems.push(format!("re = {} must be positive", f.re));
        }
        if !(f.eta_r > 0.0 && f.eta_r <= 1.0) {
            problems.push(format!("eta_r = {} must be in (0, 1]", f.eta_r));
        }
        match f.polymer {
            None if f.eta_r != 1.0 => {
                problems.push("a Newtonian fluid has eta_r = 1".into());
            }
            Some(p) => {
                if !(p.de.is_finite() && p.de > 0.0) {
                    problems.push(format!("de = {} must be positive", p.de));
                }
                if !(0.0..=0.5).contains(&p.alpha) {
                    problems.push(format!("alpha = {} must be in [0, 0.5]", p.alpha));
                }
                if self.formulation == Formulation::Log
                    && self.conformation == ConformationArithmetic::F32
                {
                    problems.push(
                        "the log formulation runs in f64 arithmetic only (conformation arithmetic f32 is the conformation form's)".into(),
                    );
                }
            }
            None => {}
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(ConfigError { problems })
        }
    }
}

impl Model {
    /// Builds a fluid-only model and its initial state. Allocates only what the fluid needs.
    pub fn new(cfg: ModelConfig) -> Result<Self, ConfigError> {
        Self::with_scene(cfg, &Scene::default())
    }

    /// Builds the model of a scene with particles (none: the same as [`Model::new`]).
    pub fn with_scene(cfg: ModelConfig, scene: &Scene) -> Result<Self, ConfigError> {
        cfg.check()?;
        let grid = cfg.grid;
        let n = grid.cell_len();
        let mut u = vec![0.0; n];
        if cfg.initial == InitialFlow::Couette {
            let shear = 2.0 * WALL_SPEED / grid.ly();
            for j in 0..grid.ny {
                let y = grid.yc(j);
                u[grid.plane_range(j)].fill(shear * y);
            }
        }
        let conf = cfg
            .fluid
            .polymer
            .map(|_| vec![0.0; ConfLayout::of(&grid).field_len()]);
        // B = I: Ψ = 0
        let log_conf = uses_log(&cfg).then(|| vec![0.0; ConfLayout::of(&grid).field_len()]);
        let state = State {
            u,
            v: vec![0.0; grid.v_len()],
            w: vec![0.0; n],
            p: vec![0.0; n],
            conf,
            log_conf,
            g_prev: None,
            step: 0,
            particles: Vec::new(),
            pairs: Vec::new(),
        };
        let mut model = Self::with_state(cfg, state);
        if let Some(states) = model.attach_scene(scene)? {
            model.state.particles = states;
        }
        Ok(model)
    }

    /// Builds the particle workspace of `scene` (nothing for an empty one) and returns the
    /// particles' initial states.
    fn attach_scene(&mut self, scene: &Scene) -> Result<Option<Vec<ParticleState>>, ConfigError> {
        if scene.particles.is_empty() {
            return Ok(None);
        }
        let grid = self.cfg.grid;
        let n = grid.cell_len();
        let (particles, states) = Particles::new(
            &grid,
            &scene.particles,
            scene.spacing,
            scene.contact,
            scene.kernel,
        )
        .map_err(|e: GeometryError| ConfigError {
            problems: vec![e.to_string()],
        })?;
        self.scene = scene.clone();
        self.stages = stages::selected(self.cfg.fluid.polymer.is_some(), scene);
        self.ws.particles = Some(ParticleWork {
            particles,
            forcing: [vec![0.0; n], vec![0.0; grid.v_len()], vec![0.0; n]],
            rows: Default::default(),
        });
        Ok(Some(states))
    }

    /// Builds the model of `scene` around a restored state. The caller checked the field
    /// lengths; this checks the particles against the scene.
    pub(crate) fn from_checkpoint(
        cfg: ModelConfig,
        scene: &Scene,
        state: State,
    ) -> Result<Self, ConfigError> {
        cfg.check()?;
        let mut model = Self::with_state(cfg, state);
        let mut problems = Vec::new();
        let count = model.state.particles.len();
        if count != scene.particles.len() {
            problems.push(format!(
                "{count} particle state(s) for a scene of {} particle(s)",
                scene.particles.len()
            ));
        }
        let sorted = model.state.pairs.windows(2).all(|w| w[0].key < w[1].key);
        let known = model
            .state
            .pairs
            .iter()
            .all(|p| p.key.i < p.key.j && p.key.j < count);
        if !(sorted && known) {
            problems.push(format!(
                "the pair histories are not sorted pairs i < j of the {count} particle(s)"
            ));
        }
        if problems.is_empty() && model.attach_scene(scene)?.is_some() {
            let pw = model.ws.particles.as_ref().expect("attached");
            for (n, (nodes, s)) in pw
                .particles
                .node_counts()
                .into_iter()
                .zip(&model.state.particles)
                .enumerate()
            {
                if s.multiplier.len() != nodes {
                    problems.push(format!(
                        "particle {n}: {} multiplier values for {nodes} Lagrangian nodes",
                        s.multiplier.len()
                    ));
                }
            }
        }
        if problems.is_empty() {
            Ok(model)
        } else {
            Err(ConfigError { problems })
        }
    }

    /// Builds the fluid model around an existing state (a restored checkpoint).
    pub fn with_state(cfg: ModelConfig, state: State) -> Self {
        let grid = cfg.grid;
        let n = grid.cell_len();
        let ws = Workspace {
            g: [vec![0.0; n], vec![0.0; grid.v_len()], vec![0.0; n]],
            rhs: [vec![0.0; n], vec![0.0; grid.v_len()], vec![0.0; n]],
            phi: vec![0.0; n],
            conf_new: cfg
                .fluid
                .polymer
                .map(|_| vec![0.0; ConfLayout::of(&grid).field_len()]),
            f32: uses_f32(&cfg).then(|| F32Work::new(&grid)),
            log: uses_log(&cfg).then(|| logconf::LogWork::new(&grid)),
            spectral: SpectralSolver::new(grid.nx, grid.ny, grid.nz, grid.h),
            rows: RowScratch::new(row_scratch_len(&grid)),
            particles: None,
        };
        Self {
            stages: stages::selected(cfg.fluid.polymer.is_some(), &Scene::default()),
            cfg,
            scene: Scene::default(),
            state,
            ws,
            profile: None,
        }
    }

    /// Starts timing each stage of every step (for benchmarks; costs a clock read per stage).
    pub fn enable_profiling(&mut self) {
        self.profile = Some(StageTimes::default());
    }

    /// Stage times accumulated since [`Model::enable_profiling`].
    pub fn stage_times(&self) -> Option<StageTimes> {
        self.profile
    }

    /// Bytes per cell that each stage of [`crate::STAGES`] must move between memory and the cores in
    /// one step, counted from the fields it reads and writes (8 bytes per value, each field
    /// once per pass that streams it, STREAM's convention: no write-allocate reads, neighbours
    /// assumed to hit in cache). The floor of a stage is these bytes over the machine's
    /// triad bandwidth (`shearflow bench --profile` prints both). Indexed by [`Stage::index`];
    /// the particle stages work per node and are not counted (0).
    pub fn streamed_bytes(&self) -> [f64; STAGE_COUNT] {
        const F: f64 = 8.0;
        let polymer = self.state.conf.is_some();
        // rhs_u, rhs_v, rhs_w: each reads u, v, w, p and its G^{n-1} (5 fields) and, with a
        // polymer, the three C components of its stress divergence; each writes G^n and the
        // right-hand side.
        let explicit = 3.0 * (5.0 + if polymer { 3.0 } else { 0.0 } + 2.0) * F;
        // One FFT/tridiagonal solve: (A) reads the field, writes the half spectra; (B) reads
        // them and the Thomas factors (one real per (y, z, kx): half a field), writes the
        // slabs; (C) reads the slabs, writes the field.
        let solve = (1.0 + 1.0 + 1.0 + 0.5 + 1.0 + 1.0 + 1.0) * F;
        // divergence (u, v, w → φ), p −= β∇²φ (p, φ → p), the Poisson solve, p += φ.
        let pressure = (4.0 + 3.0 + 3.0) * F + solve;
        // u, v, w −= Δt ∇φ: three passes reading the component and φ, writing the component.
        let projection = 3.0 * 3.0 * F;
        // Cⁿ (6) and u, v, w read, Cⁿ⁺¹ (6) written; the face fluxes stay in per-block scratch.
        // The log form adds the kept decomposition of Ψⁿ read by the update (15), and the
        // recovery of C: Ψⁿ⁺¹ (6) read, C (6) and the decomposition of Ψⁿ⁺¹ (15) written.
        let conformation = match (polymer, self.state.log_conf.is_some()) {
            (false, _) => 0.0,
            (true, false) => (6.0 + 3.0 + 6.0) * F,
            (true, true) => (6.0 + 3.0 + 6.0 + 15.0 + 6.0 + 6.0 + 15.0) * F,
        };
        let mut bytes = [0.0; STAGE_COUNT];
        for (stage, b) in [
            (Stage::Explicit, explicit),
            (Stage::Helmholtz, 3.0 * solve),
            (Stage::Pressure, pressure),
            (Stage::Projection, projection),
            (Stage::Conformation, conformation),
        ] {
            bytes[stage.index()] = b;
        }
        bytes
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.cfg.grid
    }

    /// The prognostic state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Mutable access to the prognostic state (tests and initial conditions).
    pub fn state_mut(&mut self) -> &mut State {
        if let Some(w32) = &mut self.ws.f32 {
            w32.valid = false;
        }
        if let Some(log) = &mut self.ws.log {
            log.valid = false;
        }
        &mut self.state
    }

    /// Simulated time `step · dt`.
    pub fn time(&self) -> f64 {
        self.state.step as f64 * self.cfg.dt
    }

    /// Stages, fields and memory, from what is actually allocated.
    pub fn plan(&self) -> Plan {
        let s = &self.state;
        let ws = &self.ws;
        let sum = |f: &[Vec<f64>; 3]| f.iter().map(Vec::len).sum::<usize>();
        let mut fields = vec![
            ("u", s.u.len()),
            ("v", s.v.len()),
            ("w", s.w.len()),
            ("p", s.p.len()),
        ];
        if let Some(c) = &s.conf {
            fields.push(("conformation C = B - I (6 components)", c.len()));
        }
        if let Some(c) = &s.log_conf {
            fields.push((LOG_FIELD, c.len()));
        }
        // Gⁿ⁻¹ is allocated by the first step; count it as the plan does.
        fields.push(("explicit terms G previous (3 components)", sum(&ws.g)));
        fields.push(("explicit terms G (3 components)", sum(&ws.g)));
        fields.push(("Helmholtz right-hand sides (3 components)", sum(&ws.rhs)));
        fields.push(("pressure correction phi", ws.phi.len()));
        if let Some(c) = &ws.conf_new {
            fields.push(("conformation next step (6 components)", c.len()));
        }
        let f32_bytes = ws.f32.as_ref().map_or(0, F32Work::bytes);
        let log_bytes = ws.log.as_ref().map_or(0, logconf::LogWork::bytes);
        let mut plan = Plan::new(
            &self.cfg,
            fields,
            ws.spectral.bytes() + ws.rows.bytes() + f32_bytes + log_bytes,
        );
        if let Some(pw) = &ws.particles {
            let forcing = pw.forcing.iter().map(Vec::len).sum();
            plan.add_particles(&self.cfg, &self.scene, pw.particles.node_counts(), forcing);
        }
        plan
    }

    /// Advances one step: the model's stages, in the order of [`crate::STAGES`] (solver.md
    /// §2.3), each timed when profiling is on.
    pub fn step(&mut self) {
        let coef = self.coefficients();
        let mut clock = self.profile.as_ref().map(|_| std::time::Instant::now());
        for at in 0..self.stages.len() {
            let stage = self.stages[at];
            self.run_stage(stage, coef);
            if let (Some(p), Some(c)) = (self.profile.as_mut(), clock.as_mut()) {
                let now = std::time::Instant::now();
                p.seconds[stage.index()] += (now - *c).as_secs_f64();
                p.runs[stage.index()] += 1;
                *c = now;
            }
        }
        if let Some(p) = self.profile.as_mut() {
            p.steps += 1;
        }
        self.state.step += 1;
    }

    /// The coefficients of this step's momentum equations.
    fn coefficients(&self) -> Coefficients {
        let dt = self.cfg.dt;
        let Fluid { re, eta_r, polymer } = self.cfg.fluid;
        let first = self.state.g_prev.is_none();
        // Rannacher start: the first steps treat viscosity fully implicitly (backward Euler),
        // which damps the high modes of an impulsive start that Crank–Nicolson would carry
        // along undamped (its amplification tends to −1); Crank–Nicolson afterwards.
        let startup = self.state.step < STARTUP_IMPLICIT_STEPS;
        let nu = eta_r / re;
        Coefficients {
            dt,
            nu_explicit: if startup { 0.0 } else { 0.5 * nu },
            beta: if startup { dt * nu } else { 0.5 * dt * nu },
            polymer: polymer.map_or(0.0, |p| (1.0 - eta_r) / (re * p.de)),
            ab_new: if first { 1.0 } else { 1.5 },
            ab_old: if first { 0.0 } else { -0.5 },
        }
    }

    /// Runs one stage of the step.
    fn run_stage(&mut self, stage: Stage, coef: Coefficients) {
        let grid = self.cfg.grid;
        let dt = self.cfg.dt;
        let s = &mut self.state;
        let ws = &mut self.ws;
        match stage {
            Stage::Spread => {
                // The forcing is zero away from the rows the spread touches: clear the rows of
                // the last spread only, and add it to the right-hand sides on this spread's
                // rows only (adding the zeros elsewhere changed nothing but cost three passes
                // over six fields).
                if let Some(pw) = &mut ws.particles {
                    for (f, rows) in pw.forcing.iter_mut().zip(&pw.rows) {
                        for &r in rows {
                            // row r = j · nz + k
                            let start = grid.idx(0, r / grid.nz, r % grid.nz);
                            f[start..start + grid.nx].fill(0.0);
                        }
                    }
                    let [fu, fv, fw] = &mut pw.forcing;
                    pw.particles
                        .spread_multiplier(&grid, &s.particles, fu, fv, fw);
                    pw.particles.spread_rows(&mut pw.rows);
                }
            }
            Stage::Explicit => {
                {
                    let vel = Velocity {
                        u: &s.u,
                        v: &s.v,
                        w: &s.w,
                    };
                    let conf = s.conf.as_deref().map(|data| Conf::new(data, &grid));
                    let [gu, gv, gw] = &mut ws.g;
                    let [ru, rv, rw] = &mut ws.rhs;
                    // On the first step Gⁿ⁻¹ has weight 0; the velocity stands in as a
                    // placeholder.
                    let (pu, pv, pw) = match &s.g_prev {
                        Some([a, b, c]) => (a.as_slice(), b.as_slice(), c.as_slice()),
                        None => (s.u.as_slice(), s.v.as_slice(), s.w.as_slice()),
                    };
                    momentum::rhs_u(&grid, coef, vel, &s.p, conf, pu, gu, ru);
                    momentum::rhs_v(&grid, coef, vel, &s.p, conf, pv, gv, rv);
                    momentum::rhs_w(&grid, coef, vel, &s.p, conf, pw, gw, rw);
                }
                if let Some(pw) = &ws.particles {
                    for ((rhs, f), rows) in ws.rhs.iter_mut().zip(&pw.forcing).zip(&pw.rows) {
                        for &r in rows {
                            // row r = j · nz + k
                            let start = grid.idx(0, r / grid.nz, r % grid.nz);
                            let span = start..start + grid.nx;
                            for (r, f) in rhs[span.clone()].iter_mut().zip(&f[span]) {
                                *r += dt * f;
                            }
                        }
                    }
                }
                // AB2 history: Gⁿ becomes Gⁿ⁻¹ (nothing later in the step reads either).
                match &mut s.g_prev {
                    Some(prev) => std::mem::swap(prev, &mut ws.g),
                    None => {
                        let n = grid.cell_len();
                        let fresh = [vec![0.0; n], vec![0.0; grid.v_len()], vec![0.0; n]];
                        s.g_prev = Some(std::mem::replace(&mut ws.g, fresh));
                    }
                }
            }
            Stage::Helmholtz => {
                let helm = |ybc| Operator {
                    a: 1.0,
                    b: -coef.beta,
                    ybc,
                };
                let stride = grid.stride();
                ws.spectral
                    .solve_strided(&mut ws.rhs[0], stride, helm(YBoundary::DirichletCell));
                ws.spectral.solve_strided(
                    &mut ws.rhs[1][stride..grid.ny * stride],
                    stride,
                    helm(YBoundary::DirichletFace),
                );
                ws.spectral
                    .solve_strided(&mut ws.rhs[2], stride, helm(YBoundary::DirichletCell));
            }
            Stage::Pressure => {
                // ∇²φ = ∇·ũ/Δt, p += φ − β∇²φ.
                divergence(&grid, &ws.rhs, 1.0 / dt, &mut ws.phi);
                let poisson = Operator {
                    a: 0.0,
                    b: 1.0,
                    ybc: YBoundary::Neumann,
                };
                // p gets −β∇²φ = −β ∇·ũ/Δt before φ overwrites its right-hand side.
                let beta = coef.beta;
                s.p.par_iter_mut()
                    .zip(ws.phi.par_iter())
                    .for_each(|(p, d)| *p -= beta * d);
                ws.spectral
                    .solve_strided(&mut ws.phi, grid.stride(), poisson);
                s.p.par_iter_mut()
                    .zip(ws.phi.par_iter())
                    .for_each(|(p, phi)| *p += phi);
            }
            Stage::Projection => {
                // u* = ũ − Δt∇φ, into the state.
                project(&grid, dt, &ws.phi, &mut ws.rhs);
                std::mem::swap(&mut s.u, &mut ws.rhs[0]);
                std::mem::swap(&mut s.v, &mut ws.rhs[1]);
                std::mem::swap(&mut s.w, &mut ws.rhs[2]);
            }
            Stage::RigidProjection => {
                if let Some(pw) = &mut ws.particles {
                    pw.particles
                        .project_rigid(&grid, dt, &s.particles, &s.u, &s.v, &s.w);
                }
            }
            Stage::PairSearch => {
                if let Some(pw) = &mut ws.particles {
                    pw.particles.pair_search(&grid, dt, &s.particles);
                }
            }
            Stage::Contact => {
                if let Some(pw) = &mut ws.particles {
                    pw.particles
                        .contact(&grid, dt, &mut s.particles, &mut s.pairs);
                }
            }
            Stage::Correction => {
                if let Some(pw) = &mut ws.particles {
                    pw.particles
                        .correct(&grid, dt, &mut s.particles, &mut s.u, &mut s.v, &mut s.w);
                }
            }
            Stage::Conformation => {
                // With uⁿ⁺¹.
                if let (Some(p), Some(psi), Some(new), Some(conf)) = (
                    self.cfg.fluid.polymer,
                    &mut s.log_conf,
                    &mut ws.conf_new,
                    &mut s.conf,
                ) {
                    // the log form: Ψⁿ⁺¹, then C = exp Ψⁿ⁺¹ − I for the stress
                    let vel = [s.u.as_slice(), &s.v, &s.w];
                    let work = ws.log.as_mut().expect("the log form's workspace");
                    work.advance(&grid, &p, dt, vel, psi, new, conf, &ws.rows);
                } else if let (Some(p), Some(old), Some(new)) =
                    (self.cfg.fluid.polymer, &mut s.conf, &mut ws.conf_new)
                {
                    if let Some(w32) = &mut ws.f32 {
                        w32.advance(&grid, &p, dt, [&s.u, &s.v, &s.w], old, new);
                    } else {
                        let input = conformation::Inputs {
                            vel: [&s.u, &s.v, &s.w],
                            conf: old,
                        };
                        conformation::advance(&grid, &p, dt, input, old, (new, None), &ws.rows);
                    }
                    std::mem::swap(old, new);
                }
            }
            Stage::Kinematics => {
                if let Some(pw) = &mut ws.particles {
                    pw.particles.advance(&grid, dt, &mut s.particles);
                }
            }
        }
    }

    /// The particles' stages and scratch, for the tests of `particles::coupling`.
    #[cfg(test)]
    pub(crate) fn particles_mut(&mut self) -> Option<&mut Particles> {
        self.ws.particles.as_mut().map(|pw| &mut pw.particles)
    }

    /// The shapes of the particles, in scene order; `None` without particles.
    pub fn particle_shapes(&self) -> Option<Vec<crate::particles::Spheroid>> {
        self.ws.particles.as_ref().map(|pw| pw.particles.shapes())
    }

    /// Position, axis, velocity and angular velocity of every particle now.
    pub fn particle_samples(&self) -> Vec<ParticleSample> {
        Particles::samples(&self.state.particles)
    }

    /// The sampled quantities now.
    pub fn sample(&self) -> Sample {
        let grid = &self.cfg.grid;
        let s = &self.state;
        let fluid = &self.cfg.fluid;
        let dudy = diagnostics::wall_velocity_gradient(grid, &s.u);
        let (mut wall, mut n1, mut min_eig_b) = (fluid.eta_r * dudy, 0.0, 1.0);
        if let (Some(p), Some(c)) = (fluid.polymer, &s.conf) {
            let (cxy_wall, dn, lmin) = diagnostics::polymer_stats(grid, c);
            let k = (1.0 - fluid.eta_r) / p.de;
            wall += k * cxy_wall;
            n1 = k * dn;
            min_eig_b = match &s.log_conf {
                Some(psi) => logconf::min_eig_b(grid, psi),
                None => lmin,
            };
        }
        Sample {
            t: self.time(),
            step: s.step,
            wall_shear_stress: wall,
            n1,
            max_divergence: diagnostics::max_divergence(grid, &s.u, &s.v, &s.w),
            min_eig_b,
        }
    }

    /// Health check: every value finite and bounded, `B` positive definite. Names the first
    /// offending field and cell.
    pub fn check_health(&self, sample: Option<&Sample>) -> Result<(), SolverError> {
        let grid = &self.cfg.grid;
        let s = &self.state;
        // `data` in planes of `planes` chunks of `stride` values, the first `nx·nz` of each a
        // cell plane (padding, always 0, after them)
        let bad = |field: &'static str, data: &[f64], planes: usize, stride: usize| {
            data.par_iter()
                .position_first(|x| !x.is_finite() || x.abs() > BLOW_UP)
                .map(|at| {
                    let (j, rest) = (at / (stride * planes), at % stride);
                    let value = data[at];
                    SolverError::Diverged(Divergence {
                        time: self.time(),
                        step: s.step,
                        field: field.into(),
                        cell: [rest % grid.nx, j, rest / grid.nx],
                        value,
                    })
                })
        };
        // the padding after each plane is zero, so `at % stride` lies inside the plane
        let stride = grid.stride();
        let checks = [
            bad("u", &s.u, 1, stride),
            bad("v", &s.v, 1, stride),
            bad("w", &s.w, 1, stride),
            bad("p", &s.p, 1, stride),
        ];
        if let Some(e) = checks.into_iter().flatten().next() {
            return Err(e);
        }
        for (n, p) in s.particles.iter().enumerate() {
            let values = p
                .position
                .iter()
                .chain(&p.motion.velocity)
                .chain(&p.motion.omega)
                .chain(&p.orientation.q);
            if let Some(value) = values
                .copied()
                .find(|x| !x.is_finite() || x.abs() > BLOW_UP)
            {
                let cell = |x: f64, n: usize| ((x / grid.h).floor().max(0.0) as usize).min(n - 1);
                let y = p.position[1] + 0.5 * grid.ly();
                return Err(SolverError::Diverged(Divergence {
                    time: self.time(),
                    step: s.step,
                    field: format!("particle {n}"),
                    cell: [
                        cell(p.position[0], grid.nx),
                        cell(y, grid.ny),
                        cell(p.position[2], grid.nz),
                    ],
                    value,
                }));
            }
        }
        if let Some(psi) = &s.log_conf
            && let Some(e) = bad("log-conformation", psi, 6, ConfLayout::of(grid).stride())
        {
            return Err(e);
        }
        if let Some(c) = &s.conf {
            if let Some(e) = bad("conformation", c, 6, ConfLayout::of(grid).stride()) {
                return Err(e);
            }
            let lmin = match sample {
                Some(smp) => smp.min_eig_b,
                None => match &s.log_conf {
                    Some(psi) => logconf::min_eig_b(grid, psi),
                    None => diagnostics::polymer_stats(grid, c).2,
                },
            };
            if lmin <= 0.0 {
                return Err(SolverError::Diverged(Divergence {
                    time: self.time(),
                    step: s.step,
                    field: "conformation (lost positive definiteness)".into(),
                    cell: first_non_spd(grid, c),
                    value: lmin,
                }));
            }
        }
        Ok(())
    }
}

/// Values beyond this magnitude count as a blow-up (the wall speed is ½).
const BLOW_UP: f64 = 1e8;

fn first_non_spd(grid: &Grid, data: &[f64]) -> [usize; 3] {
    let conf = Conf::new(data, grid);
    for j in 0..grid.ny {
        for k in 0..grid.nz {
            for i in 0..grid.nx {
                let g = |c| conf.get(c, i, j, k);
                use crate::conformation::{XX, XY, XZ, YY, YZ, ZZ};
                let l = diagnostics::min_eigenvalue(
                    1.0 + g(XX),
                    1.0 + g(YY),
                    1.0 + g(ZZ),
                    g(XY),
                    g(XZ),
                    g(YZ),
                );
                if l <= 0.0 {
                    return [i, j, k];
                }
            }
        }
    }
    [0, 0, 0]
}

/// `out = scale · ∇·(u, v, w)` at cell centres.
fn divergence(grid: &Grid, vel: &[Vec<f64>; 3], scale: f64, out: &mut [f64]) {
    let Grid { nx, nz, h, .. } = *grid;
    let [u, v, w] = vel;
    let c = scale / h;
    let (plane, stride) = (grid.plane(), grid.stride());
    out.par_chunks_mut(stride).enumerate().for_each(|(j, out)| {
        for (k, out) in out[..plane].chunks_exact_mut(nx).enumerate() {
            let kp = inc(k, nz);
            divergence_row(
                out,
                row(u, nx, stride, j, k),
                (row(v, nx, stride, j, k), row(v, nx, stride, j + 1, k)),
                (row(w, nx, stride, j, k), row(w, nx, stride, j, kp)),
                c,
            );
        }
    });
}

/// One x-row of [`divergence`] (`out` is `noalias`, so the loop vectorises).
#[inline(never)]
fn divergence_row(
    out: &mut [f64],
    u: &[f64],
    (vs, vn): (&[f64], &[f64]),
    (wb, wt): (&[f64], &[f64]),
    c: f64,
) {
    let nx = out.len();
    let (u, vs, vn, wb, wt) = (&u[..nx], &vs[..nx], &vn[..nx], &wb[..nx], &wt[..nx]);
    for i in 0..nx - 1 {
        out[i] = c * (u[i + 1] - u[i] + vn[i] - vs[i] + wt[i] - wb[i]);
    }
    let i = nx - 1;
    out[i] = c * (u[0] - u[i] + vn[i] - vs[i] + wt[i] - wb[i]);
}

/// `a[i] −= c (φ₁[i] − φ₀[i])` along a row (`a` is `noalias`, so the loop vectorises).
#[inline(never)]
fn project_row(a: &mut [f64], phi1: &[f64], phi0: &[f64], c: f64) {
    let n = a.len();
    let (phi1, phi0) = (&phi1[..n], &phi0[..n]);
    for i in 0..n {
        a[i] -= c * (phi1[i] - phi0[i]);
    }
}

/// `u −= Δt ∇φ` on every interior face (the wall faces of v stay 0).
fn project(grid: &Grid, dt: f64, phi: &[f64], vel: &mut [Vec<f64>; 3]) {
    let Grid { nx, ny, nz, h, .. } = *grid;
    let c = dt / h;
    let (plane, stride) = (grid.plane(), grid.stride());
    let [u, v, w] = vel;
    u.par_chunks_mut(stride).enumerate().for_each(|(j, u)| {
        for (k, u) in u[..plane].chunks_exact_mut(nx).enumerate() {
            let p = row(phi, nx, stride, j, k);
            // x-face i lies between cells i − 1 and i (periodic)
            u[0] -= c * (p[0] - p[nx - 1]);
            project_row(&mut u[1..], &p[1..], &p[..nx - 1], c);
        }
    });
    v.par_chunks_mut(stride).enumerate().for_each(|(j, v)| {
        if j == 0 || j == ny {
            return;
        }
        for (k, v) in v[..plane].chunks_exact_mut(nx).enumerate() {
            project_row(
                v,
                row(phi, nx, stride, j, k),
                row(phi, nx, stride, j - 1, k),
                c,
            );
        }
    });
    w.par_chunks_mut(stride).enumerate().for_each(|(j, w)| {
        for (k, w) in w[..plane].chunks_exact_mut(nx).enumerate() {
            let km = crate::grid::dec(k, nz);
            project_row(
                w,
                row(phi, nx, stride, j, k),
                row(phi, nx, stride, j, km),
                c,
            );
        }
    });
}
