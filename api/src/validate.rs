//! Validation of a case: every problem at once, then the resolved case.
//!
//! What is checked here needs nothing but the document. Limits that need the solver (the
//! stability limit of `dt`, the memory a grid needs, pairwise overlap of explicit particles,
//! the grid resolution of a particle) are checked when the run is planned.

use crate::case::{
    Case, Fidelity, Fluid, FluidModel, Formulation, Output, Particle, RandomParticles, Run,
    TimeStep,
};
use crate::problem::Problem;
use crate::resolved::{ResolvedCase, ResolvedFluid};
use std::f64::consts::PI;

/// Fewest cells across the gap.
pub const MIN_CELLS: u32 = 4;
/// Most cells across the gap.
pub const MAX_CELLS: u32 = 1024;
/// Most cells along a periodic direction (x or z).
pub const MAX_PERIODIC_CELLS: u32 = 65_536;
/// Largest Reynolds number.
pub const MAX_RE: f64 = 1e4;
/// Largest Deborah number.
pub const MAX_DE: f64 = 1e3;
/// Largest Giesekus mobility factor.
pub const MAX_ALPHA: f64 = 0.5;
/// Largest Deborah number of a viscoelastic case with particles. Above it the conformation
/// tensor loses positive definiteness near a particle within a few time units (measured with a
/// free spheroid a = 0.3, b = 0.15 at the centre, auto dt: De 6 at 32 cells by t = 4.3, De 8 at
/// 16 and 32 cells by t = 5.5 and 2.9, De 16 and 100 at 16 cells by t = 2.6 and 2.2; De 5 at
/// 32 cells came within 0.017 of it, and finer grids lose it sooner), so such a case is
/// refused up front instead of diverging part-way (docs/case-format.md, "The extremes").
/// De ≤ 4 is the paper's range and the largest run stably on every grid (16–64 cells) with one
/// particle; it is a limit, not a guarantee: an 18-spheroid suspension at De 3 (64 cells)
/// lost positive definiteness at t = 101. `formulation = "log"` is not limited by it.
pub const MAX_DE_WITH_PARTICLES: f64 = 4.0;
/// Longest run, in units of `H / U_c`.
pub const MAX_T_END: f64 = 1e7;
/// Shortest `t_end`: one millionth of the time unit 1/γ̇. Shorter ones make the auto step,
/// which whole steps must fit into `t_end`, small enough that `1/Δt` overflows (a fuzzed
/// `t_end = 5e-324` ran one step of Δt = 5e-324 and diverged with NaN velocities).
pub const MIN_T_END: f64 = 1e-6;
/// Most randomly placed particles.
pub const MAX_RANDOM_PARTICLES: u32 = 10_000;
/// Most particles, explicit and random together, that a case may hold (the paper's
/// suspensions have 18 and 54): the planner runs at most this many, and validation refuses
/// what it would not run.
pub const MAX_PARTICLES: usize = 64;
/// The total particle volume fraction must stay below this.
pub const MAX_VOLUME_FRACTION: f64 = 0.3;
/// Relative tolerance for `lx / h` and `lz / h` being whole numbers.
pub const WHOLE_CELLS_TOLERANCE: f64 = 1e-9;
/// Lagrangian node spacing (in units of `h`): must be above this...
pub const MIN_LAGRANGIAN_SPACING: f64 = 0.25;
/// ...and at most this.
pub const MAX_LAGRANGIAN_SPACING: f64 = 2.0;
/// The preset used when `numerics` names neither a preset nor the fields.
pub const DEFAULT_FIDELITY: Fidelity = Fidelity::Standard;
/// Lagrangian node spacing when not given, in units of `h`.
pub const DEFAULT_LAGRANGIAN_SPACING: f64 = 1.0;
/// The default `sample_every` is `min(this, t_end)`, or `t_end / MAX_SAMPLES` where that is
/// longer.
pub const DEFAULT_SAMPLE_EVERY: f64 = 0.1;
/// Default `checkpoint_every`, or `t_end / MAX_CHECKPOINTS` where that is longer.
pub const DEFAULT_CHECKPOINT_EVERY: f64 = 10.0;
/// Most time steps of a run, `t_end / dt` (checked here for a fixed `dt`, and when the run is
/// planned for `dt = "auto"`).
pub const MAX_STEPS: u64 = 10_000_000;
/// Most samples of a run after the one at t = 0, `t_end / sample_every` rounded up.
pub const MAX_SAMPLES: u64 = 100_000;
/// Most checkpoints of a run, `t_end / checkpoint_every` (checked again when the run is
/// planned, with `checkpoint_every` rounded to whole steps).
pub const MAX_CHECKPOINTS: u64 = 10_000;
/// Most field snapshots of a run after the one at t = 0, `t_end / fields_every` rounded up
/// (each is a copy of every field, up to 89 bytes a cell; see docs/case-format.md).
pub const MAX_FIELD_SNAPSHOTS: u64 = 1_000;
/// Most profile blocks of a run after the one at t = 0, `t_end / profiles_every` rounded up.
pub const MAX_PROFILES: u64 = 10_000;
/// Most time windows of the suspension statistics (`[output] particle_windows`).
pub const MAX_PARTICLE_WINDOWS: usize = 100;
/// Most bins of the volume-fraction profile φ(y) (`[output] phi_bins`).
pub const MAX_PHI_BINS: u32 = 1024;

/// How many intervals of `every` fit in `t_end`, counting a last partial one (the count of
/// samples after t = 0 when `every` is `sample_every`, of steps when it is `dt`); `f64::INFINITY`
/// where the ratio overflows. A ratio within 1e-9 above a whole number counts as it (the
/// planner's count of steps to `t_end`).
pub fn intervals(t_end: f64, every: f64) -> f64 {
    (t_end / every - 1e-9).ceil().max(1.0)
}

impl Case {
    /// Checks everything that can be checked without the solver and returns the case with
    /// every default and preset applied, or every problem found (never only the first).
    ///
    /// Pairwise overlap of explicit particles is not checked here: it needs the solver's
    /// ellipsoid distance, and the solver checks it when the run is planned (as it checks the
    /// stability limit of `dt` and the memory of the grid).
    pub fn validate(&self) -> Result<ResolvedCase, Vec<Problem>> {
        let mut c = Checker::default();

        let domain = self.domain;
        let lx_ok = c.positive("/domain/lx", "lx", domain.lx);
        let ly_ok = c.positive("/domain/ly", "ly", domain.ly);
        let lz_ok = c.positive("/domain/lz", "lz", domain.lz);
        let domain_ok = lx_ok && ly_ok && lz_ok;

        let re = self.flow.re;
        if c.finite("/flow/re", "re", re) {
            c.check("/flow/re", re > 0.0 && re <= MAX_RE, || {
                format!("re must satisfy 0 < re <= 10000; got {}", num(re))
            });
        }

        let fluid = c.fluid(&self.fluid);
        let formulation = match (self.fluid.formulation, fluid) {
            (None | Some(Formulation::Conformation), _) => Formulation::Conformation,
            (Some(Formulation::Log), _) if self.fluid.model == FluidModel::Newtonian => {
                c.push(
                    "/fluid/formulation",
                    "formulation = \"log\" applies to a viscoelastic fluid; a newtonian fluid has no conformation tensor: leave it out, or use model = \"oldroyd-b\" or \"giesekus\"",
                );
                Formulation::Conformation
            }
            (Some(Formulation::Log), Some(ResolvedFluid::Newtonian)) => {
                c.notes.push(
                    "formulation = \"log\" is ignored: de = 0 is run as a Newtonian fluid, which has no conformation tensor".into(),
                );
                Formulation::Conformation
            }
            (Some(Formulation::Log), _) => {
                c.check(
                    "/numerics/conformation_arithmetic",
                    self.numerics
                        .conformation_arithmetic
                        .is_none_or(|a| a.is_default()),
                    || {
                        "conformation_arithmetic = \"f32\" is the conformation form's: formulation = \"log\" runs in f64 only; leave conformation_arithmetic out, or use formulation = \"conformation\"".to_string()
                    },
                );
                Formulation::Log
            }
        };
        if let Some(arithmetic) = self.numerics.conformation_arithmetic {
            c.check(
                "/numerics/conformation_arithmetic",
                self.fluid.model != FluidModel::Newtonian || arithmetic.is_default(),
                || {
                    format!(
                        "conformation_arithmetic = \"{arithmetic}\" applies to a viscoelastic fluid; a newtonian fluid has no conformation tensor: leave it out, or use model = \"oldroyd-b\" or \"giesekus\""
                    )
                },
            );
        }

        // Numerics: explicit fields override the preset.
        let preset = self.numerics.fidelity.unwrap_or(DEFAULT_FIDELITY);
        let cells = self.numerics.cells.unwrap_or_else(|| preset.cells());
        let cells_ok = c.check(
            "/numerics/cells",
            (MIN_CELLS..=MAX_CELLS).contains(&cells),
            || {
                format!(
                    "cells (across the gap) must be between {MIN_CELLS} and {MAX_CELLS}; got {cells}"
                )
            },
        );
        let dt = self.numerics.dt.unwrap_or_else(|| preset.dt());
        if let TimeStep::Fixed(step) = dt
            && c.finite("/numerics/dt", "dt", step)
            && c.check("/numerics/dt", step > 0.0, || {
                format!("dt must be \"auto\" or a number > 0; got {}", num(step))
            })
        {
            c.steps(step, self.run.t_end);
        }
        let spacing = self
            .numerics
            .lagrangian_spacing
            .unwrap_or(DEFAULT_LAGRANGIAN_SPACING);
        if c.finite(
            "/numerics/lagrangian_spacing",
            "lagrangian_spacing",
            spacing,
        ) {
            c.check(
                "/numerics/lagrangian_spacing",
                spacing > MIN_LAGRANGIAN_SPACING && spacing <= MAX_LAGRANGIAN_SPACING,
                || {
                    format!(
                        "lagrangian_spacing (in units of h) must satisfy 0.25 < lagrangian_spacing <= 2; got {}",
                        num(spacing)
                    )
                },
            );
        }

        // The grid: h = ly / cells, the same in x and z.
        // Each periodic length is checked on its own, so a bad lz does not hide a bad lx.
        let mut grid = None;
        if ly_ok && cells_ok {
            let h = domain.ly / f64::from(cells);
            let nx = lx_ok
                .then(|| c.periodic_cells("/domain/lx", "lx", "x", domain.lx, h, domain.ly, cells))
                .flatten();
            let nz = lz_ok
                .then(|| c.periodic_cells("/domain/lz", "lz", "z", domain.lz, h, domain.ly, cells))
                .flatten();
            if let (Some(nx), Some(nz)) = (nx, nz) {
                grid = Some((h, nx, nz));
            }
        }

        let run = c.run(&self.run);
        let with_particles = !self.particles.is_empty() || self.random_particles.is_some();
        // the log form keeps B positive definite by construction: the limit is the
        // conformation form's
        let conformation = formulation == Formulation::Conformation;
        if let (true, true, Some(de)) = (with_particles, conformation, self.fluid.de) {
            let viscoelastic = self.fluid.model != FluidModel::Newtonian;
            c.check(
                "/fluid/de",
                // a de that is not finite has its own problem
                !viscoelastic || !de.is_finite() || de <= MAX_DE_WITH_PARTICLES,
                || {
                    format!(
                        "de = {} with particles: above de = {MAX_DE_WITH_PARTICLES} the conformation tensor loses positive definiteness near a particle within a few time units (de = 6 by t = 4.3 at 32 cells, de = 8 by t = 2.9; docs/case-format.md, \"The extremes\"), so it is refused rather than left to diverge: use de <= {MAX_DE_WITH_PARTICLES} with particles, or formulation = \"log\", which keeps B positive definite by construction (a fluid without particles runs up to de = {MAX_DE})",
                        num(de)
                    )
                },
            );
        }
        let output = run.map(|(t_end, _, _)| {
            c.output(
                &self.output,
                t_end,
                cells_ok.then_some(cells),
                with_particles,
            )
        });

        let mut particles = Vec::with_capacity(self.particles.len());
        // The volume fraction needs every semi-axis to be usable.
        let mut shapes_ok = true;
        for (i, particle) in self.particles.iter().enumerate() {
            let (shape_ok, resolved) = c.particle(i, particle, &domain, (lx_ok, ly_ok, lz_ok));
            shapes_ok &= shape_ok;
            particles.extend(resolved);
        }

        let random = self.random_particles;
        let mut random_count_ok = true;
        if let Some(random) = &random {
            let (count_ok, shape_ok) = c.random_particles(random, &domain, ly_ok);
            shapes_ok &= count_ok && shape_ok;
            random_count_ok = count_ok;
        }
        if random_count_ok {
            let count = self.particles.len() + random.map_or(0, |r| r.count as usize);
            let pointer = if random.is_some() {
                "/random_particles/count"
            } else {
                "/particles"
            };
            c.check(pointer, count <= MAX_PARTICLES, || {
                format!(
                    "{count} particles: a case holds at most {MAX_PARTICLES} particles, explicit and random together"
                )
            });
        }

        if domain_ok && shapes_ok {
            c.volume_fraction(&domain, &self.particles, random.as_ref());
        }

        let (Some(fluid), Some(grid), Some(run)) = (fluid, grid, run) else {
            debug_assert!(!c.problems.is_empty(), "a check failed without a problem");
            return Err(c.problems);
        };
        if !c.problems.is_empty() {
            return Err(c.problems);
        }
        let (h, nx, nz) = grid;
        let (t_end, sample_every, checkpoint_every) = run;
        let output = output.unwrap_or_default();
        Ok(ResolvedCase {
            name: self.name.clone(),
            domain,
            re,
            fluid,
            initial_flow: self.initial.flow,
            cells,
            nx,
            ny: cells,
            nz,
            h,
            dt,
            lagrangian_spacing: spacing,
            transfer_kernel: self.numerics.transfer_kernel.unwrap_or_default(),
            conformation_arithmetic: self.numerics.conformation_arithmetic.unwrap_or_default(),
            formulation,
            t_end,
            sample_every,
            checkpoint_every,
            particles,
            random_particles: random,
            output,
            notes: c.notes,
        })
    }
}

impl ResolvedCase {
    /// The case that continues this one to a later `t_end` (`POST /v1/runs/{id}/extend`):
    /// the same case with `t_end` moved and `dt` fixed to `dt`, the step this case's run
    /// took (its plan's, which for `dt = "auto"` depends on `t_end`), so that a run of the
    /// extended case takes the same steps and writes the same outputs as this one up to this
    /// one's end, and can resume from its checkpoints. Every run-control limit is checked
    /// again for the new `t_end` (samples, checkpoints, snapshots, steps); the problems point
    /// into the case (`/run/t_end`, ...).
    pub fn extended(&self, t_end: f64, dt: f64) -> Result<ResolvedCase, Vec<Problem>> {
        let mut c = Checker::default();
        let run = c.run(&crate::case::Run {
            t_end,
            sample_every: Some(self.sample_every),
            checkpoint_every: Some(self.checkpoint_every),
        });
        if run.is_some() {
            c.check("/run/t_end", t_end > self.t_end, || {
                format!(
                    "an extension must end later than the run it continues: t_end = {} is not after {}",
                    num(t_end),
                    num(self.t_end)
                )
            });
            if c.finite("/numerics/dt", "dt", dt)
                && c.check("/numerics/dt", dt > 0.0, || {
                    format!("dt must be a number > 0; got {}", num(dt))
                })
            {
                c.steps(dt, t_end);
            }
            let with_particles = !self.particles.is_empty() || self.random_particles.is_some();
            c.output(&self.output, t_end, Some(self.cells), with_particles);
        }
        if !c.problems.is_empty() {
            return Err(c.problems);
        }
        Ok(ResolvedCase {
            t_end,
            dt: TimeStep::Fixed(dt),
            ..self.clone()
        })
    }
}

/// A number as it appears in messages: shortest form that reads back the same, with an
/// exponent for very large or small magnitudes (`0.5`, `1e-9`, `NaN`, `inf`).
fn num(x: f64) -> String {
    format!("{x:?}")
}

/// A count as it appears in messages: a whole number, or [`num`]'s form beyond 2⁵³.
fn count(x: f64) -> String {
    if x < 9.007_199_254_740_992e15 {
        format!("{x:.0}")
    } else {
        num(x)
    }
}

/// Volume of a spheroid of semi-axes `a`, `b`, `b`.
fn spheroid_volume(a: f64, b: f64) -> f64 {
    4.0 / 3.0 * PI * a * b * b
}

#[derive(Default)]
struct Checker {
    problems: Vec<Problem>,
    notes: Vec<String>,
}

impl Checker {
    fn push(&mut self, pointer: impl Into<String>, message: impl Into<String>) {
        self.problems.push(Problem::new(pointer, message));
    }

    /// Records a problem unless `ok`; returns `ok`.
    fn check(&mut self, pointer: &str, ok: bool, message: impl FnOnce() -> String) -> bool {
        if !ok {
            self.push(pointer, message());
        }
        ok
    }

    /// Records a problem unless `x` is finite (TOML can carry `nan` and `inf`).
    fn finite(&mut self, pointer: &str, field: &str, x: f64) -> bool {
        self.check(pointer, x.is_finite(), || {
            format!("{field} must be a finite number; got {}", num(x))
        })
    }

    /// Finite and > 0.
    fn positive(&mut self, pointer: &str, field: &str, x: f64) -> bool {
        self.finite(pointer, field, x)
            && self.check(pointer, x > 0.0, || {
                format!("{field} must be > 0; got {}", num(x))
            })
    }

    fn fluid(&mut self, fluid: &Fluid) -> Option<ResolvedFluid> {
        let model = fluid.model;
        // Every number given must be finite, whether or not the model uses it.
        let de = self.finite_opt("/fluid/de", "de", fluid.de);
        let alpha = self.finite_opt("/fluid/alpha", "alpha", fluid.alpha);
        let eta_r = self.finite_opt("/fluid/eta_r", "eta_r", fluid.eta_r);
        let (de, alpha, eta_r) = (de?, alpha?, eta_r?);

        if model == FluidModel::Newtonian {
            let mut ok = true;
            if let Some(de) = de {
                ok &= self.check("/fluid/de", de == 0.0, || {
                    format!(
                        "de must be absent or 0 for model = \"newtonian\"; got {}: use model = \"oldroyd-b\" or \"giesekus\" for a viscoelastic fluid",
                        num(de)
                    )
                });
            }
            if let Some(alpha) = alpha {
                ok &= self.check("/fluid/alpha", alpha == 0.0, || {
                    format!(
                        "alpha must be absent or 0 for model = \"newtonian\"; got {}: use model = \"giesekus\" for alpha > 0",
                        num(alpha)
                    )
                });
            }
            if let Some(eta_r) = eta_r {
                self.notes.push(format!(
                    "eta_r = {} is ignored: a Newtonian fluid has viscosity eta_0 (eta_r = 1)",
                    num(eta_r)
                ));
            }
            return ok.then_some(ResolvedFluid::Newtonian);
        }

        let name = model.as_str();
        let de_ok = match de {
            None => {
                self.push(
                    "/fluid/de",
                    format!(
                        "de is required for model = \"{name}\": 0 <= de <= 1000 (de = 0 is a Newtonian fluid)"
                    ),
                );
                false
            }
            Some(de) => self.check("/fluid/de", (0.0..=MAX_DE).contains(&de), || {
                format!(
                    "de must satisfy 0 <= de <= 1000 for model = \"{name}\"; got {}",
                    num(de)
                )
            }),
        };
        // With de = 0 the polymer has no memory: the fluid is Newtonian and alpha and eta_r
        // may be left out (but are still range-checked when given: a value out of range is a
        // mistake in any case).
        let newtonian = de == Some(0.0);

        let alpha_ok = match (model, alpha) {
            (FluidModel::OldroydB, None) => true,
            (FluidModel::OldroydB, Some(alpha)) => self.check("/fluid/alpha", alpha == 0.0, || {
                format!(
                    "alpha must be absent or 0 for model = \"oldroyd-b\"; got {}: use model = \"giesekus\" for alpha > 0",
                    num(alpha)
                )
            }),
            (_, None) if newtonian => true,
            (_, None) => {
                self.push(
                    "/fluid/alpha",
                    "alpha is required for model = \"giesekus\": the mobility factor, 0 < alpha <= 0.5",
                );
                false
            }
            (_, Some(0.0)) => {
                self.push(
                    "/fluid/alpha",
                    "alpha must satisfy 0 < alpha <= 0.5 for model = \"giesekus\"; got 0.0: use model = \"oldroyd-b\" for alpha = 0",
                );
                false
            }
            (_, Some(alpha)) => self.check(
                "/fluid/alpha",
                alpha > 0.0 && alpha <= MAX_ALPHA,
                || {
                    format!(
                        "alpha must satisfy 0 < alpha <= 0.5 for model = \"giesekus\"; got {}",
                        num(alpha)
                    )
                },
            ),
        };

        let eta_r_ok = match eta_r {
            None if newtonian => true,
            None => {
                self.push(
                    "/fluid/eta_r",
                    format!(
                        "eta_r is required for model = \"{name}\": the solvent viscosity ratio eta_s / eta_0, 0 < eta_r <= 1"
                    ),
                );
                false
            }
            Some(eta_r) => self.check("/fluid/eta_r", eta_r > 0.0 && eta_r <= 1.0, || {
                format!(
                    "eta_r (eta_s / eta_0) must satisfy 0 < eta_r <= 1; got {}",
                    num(eta_r)
                )
            }),
        };

        if !(de_ok && eta_r_ok && alpha_ok) {
            return None;
        }
        let de = de?;
        if newtonian {
            self.notes.push(format!(
                "de = 0: model = \"{name}\" is run as a Newtonian fluid of viscosity eta_0 (the paper's De = 0); eta_r and alpha are ignored"
            ));
            return Some(ResolvedFluid::Newtonian);
        }
        let eta_r = eta_r?;
        Some(match model {
            FluidModel::OldroydB => ResolvedFluid::OldroydB { de, eta_r },
            _ => ResolvedFluid::Giesekus {
                de,
                alpha: alpha?,
                eta_r,
            },
        })
    }

    /// `None` when the value is given and not finite (a problem is recorded); otherwise the
    /// value as given.
    fn finite_opt(&mut self, pointer: &str, field: &str, x: Option<f64>) -> Option<Option<f64>> {
        match x {
            Some(x) if !self.finite(pointer, field, x) => None,
            x => Some(x),
        }
    }

    /// Cells along a periodic direction: `len / h` must be a whole number, at least 2.
    fn periodic_cells(
        &mut self,
        pointer: &str,
        field: &str,
        axis: &str,
        len: f64,
        h: f64,
        ly: f64,
        cells: u32,
    ) -> Option<u32> {
        let ratio = len / h;
        if !ratio.is_finite() || ratio > f64::from(MAX_PERIODIC_CELLS) + 0.5 {
            self.push(
                pointer,
                format!(
                    "{field} / h = {} / {} gives {} cells along {axis}; at most {MAX_PERIODIC_CELLS} are allowed ({field} <= {})",
                    num(len),
                    num(h),
                    num(ratio.round()),
                    num(f64::from(MAX_PERIODIC_CELLS) * h)
                ),
            );
            return None;
        }
        let n = ratio.round();
        if (ratio - n).abs() > WHOLE_CELLS_TOLERANCE * ratio {
            let lower = ratio.floor().max(2.0);
            let upper = ratio.ceil().max(lower + 1.0);
            self.push(
                pointer,
                format!(
                    "{field} / h = {} / {} = {} is not a whole number of cells along {axis} (h = ly / cells = {} / {cells} must divide {field}): use {field} = {} ({} cells) or {field} = {} ({} cells), or change cells",
                    num(len),
                    num(h),
                    num(ratio),
                    num(ly),
                    num(lower * h),
                    lower,
                    num(upper * h),
                    upper,
                ),
            );
            return None;
        }
        if n < 2.0 {
            self.push(
                pointer,
                format!(
                    "{field} / h = {} / {} gives {n} cell along {axis}; at least 2 are needed: {field} >= 2 h = {}",
                    num(len),
                    num(h),
                    num(2.0 * h)
                ),
            );
            return None;
        }
        // In range: 2 <= n <= MAX_PERIODIC_CELLS, and n is whole, so the cast is exact.
        Some(n as u32)
    }

    /// A fixed `dt` must reach `t_end` in at most [`MAX_STEPS`] steps (checked only where
    /// `t_end` itself is usable; its own problem is reported by [`Checker::run`]).
    fn steps(&mut self, dt: f64, t_end: f64) {
        if !(t_end.is_finite() && (MIN_T_END..=MAX_T_END).contains(&t_end)) {
            return;
        }
        let steps = intervals(t_end, dt);
        self.check("/numerics/dt", steps <= MAX_STEPS as f64, || {
            format!(
                "dt = {} takes {} steps to t_end = {}; at most {MAX_STEPS} steps are allowed (dt >= {:.4e} for this t_end)",
                num(dt),
                count(steps),
                num(t_end),
                t_end / MAX_STEPS as f64
            )
        });
    }

    /// `(t_end, sample_every, checkpoint_every)` with defaults applied.
    fn run(&mut self, run: &Run) -> Option<(f64, f64, f64)> {
        let t_end = run.t_end;
        let t_end_ok = self.finite("/run/t_end", "t_end", t_end)
            && self.check(
                "/run/t_end",
                (MIN_T_END..=MAX_T_END).contains(&t_end),
                || {
                    format!(
                        "t_end must satisfy 1e-6 <= t_end <= 1e7; got {}",
                        num(t_end)
                    )
                },
            );

        let sample_every = match run.sample_every {
            // Never more than MAX_SAMPLES by default: a long run samples less often.
            None => t_end_ok.then(|| {
                DEFAULT_SAMPLE_EVERY
                    .max(t_end / MAX_SAMPLES as f64)
                    .min(t_end)
            }),
            Some(s) => {
                let ok = self.finite("/run/sample_every", "sample_every", s)
                    && if t_end_ok {
                        self.check("/run/sample_every", s > 0.0 && s <= t_end, || {
                            format!(
                                "sample_every must satisfy 0 < sample_every <= t_end = {}; got {}",
                                num(t_end),
                                num(s)
                            )
                        }) && self.check(
                            "/run/sample_every",
                            intervals(t_end, s) <= MAX_SAMPLES as f64,
                            || {
                                format!(
                                    "sample_every = {} gives {} samples to t_end = {}; at most {MAX_SAMPLES} are allowed (sample_every >= {} for this t_end)",
                                    num(s),
                                    count(intervals(t_end, s)),
                                    num(t_end),
                                    num(t_end / MAX_SAMPLES as f64)
                                )
                            },
                        )
                    } else {
                        self.check("/run/sample_every", s > 0.0, || {
                            format!("sample_every must be > 0; got {}", num(s))
                        })
                    };
                ok.then_some(s)
            }
        };

        // Never more than MAX_CHECKPOINTS by default: a long run checkpoints less often.
        let checkpoint_every = run.checkpoint_every.unwrap_or_else(|| {
            if t_end_ok {
                DEFAULT_CHECKPOINT_EVERY.max(t_end / MAX_CHECKPOINTS as f64)
            } else {
                DEFAULT_CHECKPOINT_EVERY
            }
        });
        let checkpoint_ok = self.positive(
            "/run/checkpoint_every",
            "checkpoint_every",
            checkpoint_every,
        ) && (!t_end_ok
            || self.check(
                "/run/checkpoint_every",
                (t_end / checkpoint_every).floor() <= MAX_CHECKPOINTS as f64,
                || {
                    format!(
                        "checkpoint_every = {} gives {} checkpoints to t_end = {}; at most {MAX_CHECKPOINTS} are allowed (checkpoint_every >= {} for this t_end)",
                        num(checkpoint_every),
                        count((t_end / checkpoint_every).floor()),
                        num(t_end),
                        num(t_end / MAX_CHECKPOINTS as f64)
                    )
                },
            ));

        match (t_end_ok, sample_every, checkpoint_ok) {
            (true, Some(sample_every), true) => Some((t_end, sample_every, checkpoint_every)),
            _ => None,
        }
    }

    /// Checks `[output]` against the (valid) `t_end`: each interval in `(0, t_end]` and at most
    /// its limit of outputs; the windows of the suspension statistics (with particles only,
    /// inside `[0, t_end]`, in order, not overlapping, at most [`MAX_PARTICLE_WINDOWS`]) and
    /// `phi_bins` (with windows only, default `cells`, when they are valid).
    fn output(
        &mut self,
        output: &Output,
        t_end: f64,
        cells: Option<u32>,
        with_particles: bool,
    ) -> Output {
        let windows = self.particle_windows(&output.particle_windows, t_end, with_particles);
        let phi_bins = match output.phi_bins {
            Some(bins) => {
                let in_range = self.check(
                    "/output/phi_bins",
                    (1..=MAX_PHI_BINS).contains(&bins),
                    || format!("phi_bins must be between 1 and {MAX_PHI_BINS}; got {bins}"),
                );
                let used = self.check(
                    "/output/phi_bins",
                    !in_range || !output.particle_windows.is_empty(),
                    || {
                        "phi_bins applies to particle_windows, which this case does not set: add particle_windows = [[t_start, t_end]] or leave phi_bins out".into()
                    },
                );
                (in_range && used).then_some(bins)
            }
            None => (!windows.is_empty()).then_some(cells).flatten(),
        };
        let mut output = self.output_intervals(output, t_end);
        output.particle_windows = windows;
        output.phi_bins = phi_bins;
        output
    }

    /// Checks `particle_windows`: every bound finite, `0 <= t_start < t_end <= run.t_end`,
    /// each window starting at or after the end of the one before (windows may touch: a
    /// sample at a shared bound counts in both), at most [`MAX_PARTICLE_WINDOWS`], and a
    /// case with particles. Returns the windows when all of them are valid, else none.
    fn particle_windows(
        &mut self,
        windows: &[[f64; 2]],
        t_end: f64,
        with_particles: bool,
    ) -> Vec<[f64; 2]> {
        const POINTER: &str = "/output/particle_windows";
        if windows.is_empty() {
            return Vec::new();
        }
        let mut ok = self.check(POINTER, with_particles, || {
            "particle_windows are statistics of the particles, and this case has none: add [[particles]] or [random_particles], or leave particle_windows out".into()
        });
        ok &= self.check(POINTER, windows.len() <= MAX_PARTICLE_WINDOWS, || {
            format!(
                "{} particle_windows: at most {MAX_PARTICLE_WINDOWS} are allowed",
                windows.len()
            )
        });
        let mut previous_end: Option<f64> = None;
        for (n, &[start, end]) in windows.iter().enumerate() {
            let at = format!("{POINTER}/{n}");
            let start_ok = self.finite(&format!("{at}/0"), "t_start", start);
            let end_ok = self.finite(&format!("{at}/1"), "t_end", end);
            if !(start_ok && end_ok) {
                ok = false;
                previous_end = None;
                continue;
            }
            let inside = self.check(&at, 0.0 <= start && end <= t_end, || {
                format!(
                    "window [{}, {}] must lie inside the run, [0, t_end = {}]",
                    num(start),
                    num(end),
                    num(t_end)
                )
            });
            let ordered = self.check(&at, start < end, || {
                format!(
                    "window [{}, {}] must start before it ends (t_start < t_end)",
                    num(start),
                    num(end)
                )
            });
            let apart = match previous_end {
                Some(prev) => self.check(&at, start >= prev, || {
                    format!(
                        "window [{}, {}] starts before the end of window {} (t_end = {}): windows must be in increasing time order and must not overlap",
                        num(start),
                        num(end),
                        n - 1,
                        num(prev)
                    )
                }),
                None => true,
            };
            ok &= inside && ordered && apart;
            previous_end = Some(end);
        }
        if ok { windows.to_vec() } else { Vec::new() }
    }

    /// Checks the intervals of `[output]` against the (valid) `t_end`: each in `(0, t_end]`
    /// and at most its limit of outputs.
    fn output_intervals(&mut self, output: &Output, t_end: f64) -> Output {
        let mut every = |pointer: &str, name: &str, value: Option<f64>, most: u64, what: &str| {
            let e = value?;
            let ok = self.finite(pointer, name, e)
                && self.check(pointer, e > 0.0 && e <= t_end, || {
                    format!(
                        "{name} must satisfy 0 < {name} <= t_end = {}; got {}",
                        num(t_end),
                        num(e)
                    )
                })
                && self.check(pointer, intervals(t_end, e) <= most as f64, || {
                    format!(
                        "{name} = {} gives {} {what} to t_end = {}; at most {most} are allowed ({name} >= {} for this t_end)",
                        num(e),
                        count(intervals(t_end, e)),
                        num(t_end),
                        num(t_end / most as f64)
                    )
                });
            ok.then_some(e)
        };
        Output {
            fields_every: every(
                "/output/fields_every",
                "fields_every",
                output.fields_every,
                MAX_FIELD_SNAPSHOTS,
                "field snapshots",
            ),
            profiles_every: every(
                "/output/profiles_every",
                "profiles_every",
                output.profiles_every,
                MAX_PROFILES,
                "profile blocks",
            ),
            ..Output::default()
        }
    }

    /// Checks semi-axes `a >= b > 0` at `base` (`/particles/3` or `/random_particles`).
    fn shape(&mut self, base: &str, a: f64, b: f64) -> bool {
        let a_ok = self.positive(&format!("{base}/a"), "a", a);
        let b_ok = self.positive(&format!("{base}/b"), "b", b);
        a_ok && b_ok
            && self.check(&format!("{base}/b"), b <= a, || {
                format!(
                    "b (the semi-minor axis) must satisfy 0 < b <= a = {}; got {}: a is the semi-major axis, along the orientation (a = b is a sphere)",
                    num(a),
                    num(b)
                )
            })
    }

    /// Whether the semi-axes are usable, and the particle with its orientation normalised
    /// (`None` when its shape or orientation is unusable). A misplaced particle is still
    /// returned: its problems are recorded.
    fn particle(
        &mut self,
        i: usize,
        particle: &Particle,
        domain: &crate::case::Domain,
        (lx_ok, ly_ok, lz_ok): (bool, bool, bool),
    ) -> (bool, Option<Particle>) {
        let base = format!("/particles/{i}");
        let (a, b) = (particle.a, particle.b);
        let shape_ok = self.shape(&base, a, b);

        let mut orientation_finite = true;
        for (k, &p) in particle.orientation.iter().enumerate() {
            orientation_finite &= self.finite(&format!("{base}/orientation/{k}"), "orientation", p);
        }
        let orientation = if orientation_finite {
            let normalised = normalise(particle.orientation);
            if normalised.is_none() {
                self.push(
                    format!("{base}/orientation"),
                    "orientation (the direction of the major axis) must not be the zero vector",
                );
            }
            normalised
        } else {
            None
        };

        let mut position_finite = [true; 3];
        for (k, &x) in particle.position.iter().enumerate() {
            position_finite[k] = self.finite(&format!("{base}/position/{k}"), "position", x);
        }
        let [x, y, z] = particle.position;
        let (lx, ly, lz) = (domain.lx, domain.ly, domain.lz);
        if lx_ok && position_finite[0] {
            self.check(
                &format!("{base}/position/0"),
                (0.0..lx).contains(&x),
                || {
                    format!(
                        "x (position[0]) must satisfy 0 <= x < lx = {}; got {}",
                        num(lx),
                        num(x)
                    )
                },
            );
        }
        let y_inside = ly_ok
            && position_finite[1]
            && self.check(
                &format!("{base}/position/1"),
                y > -ly / 2.0 && y < ly / 2.0,
                || {
                    format!(
                        "y (position[1]) must lie between the walls, -ly/2 < y < ly/2 = {}; got {}",
                        num(ly / 2.0),
                        num(y)
                    )
                },
            );
        if lz_ok && position_finite[2] {
            self.check(
                &format!("{base}/position/2"),
                (0.0..lz).contains(&z),
                || {
                    format!(
                        "z (position[2]) must satisfy 0 <= z < lz = {}; got {}",
                        num(lz),
                        num(z)
                    )
                },
            );
        }

        let density_ok = self.density_ratio(&base, particle.density_ratio);
        let (true, true, Some(p)) = (shape_ok, density_ok, orientation) else {
            return (shape_ok && density_ok, None);
        };

        if y_inside {
            self.walls(&base, i, a, b, p, y, ly);
        }
        if lx_ok {
            self.own_image(&base, i, a, b, p[0], "x", "lx", lx);
        }
        if lz_ok {
            self.own_image(&base, i, a, b, p[2], "z", "lz", lz);
        }

        let resolved = Particle {
            orientation: p,
            ..*particle
        };
        (true, Some(resolved))
    }

    /// `ρ_p/ρ_f` of a particle: finite and above ½. The particle sub-problem is explicit in
    /// the particle's own inertia (solver.md §2.3 step 4): `Uⁿ⁺¹ = (1 − 1/ρ_r) Uⁿ + …`, which
    /// amplifies `Uⁿ` once `|1 − 1/ρ_r| ≥ 1`, i.e. for `ρ_r ≤ ½`.
    fn density_ratio(&mut self, base: &str, rho: Option<f64>) -> bool {
        let Some(rho) = rho else { return true };
        let pointer = format!("{base}/density_ratio");
        self.finite(&pointer, "density_ratio", rho)
            && self.check(&pointer, rho > 0.5, || {
                format!(
                    "density_ratio (particle over fluid density) must be > 0.5: lighter particles make the explicit particle sub-problem unstable (U_new = (1 - 1/density_ratio) U_old + ..., amplified once |1 - 1/density_ratio| >= 1); got {}",
                    num(rho)
                )
            })
    }

    /// The particle must not touch or cross a wall at t = 0.
    fn walls(&mut self, base: &str, i: usize, a: f64, b: f64, p: [f64; 3], y: f64, ly: f64) {
        // Half-height of the spheroid along y: the support function in direction e_y.
        let half_height = (b * b + (a * a - b * b) * p[1] * p[1]).sqrt();
        let pointer = format!("{base}/position");
        if 2.0 * half_height >= ly {
            self.push(
                pointer,
                format!(
                    "particle {i} does not fit between the walls: its height along y is {} (orientation [{}, {}, {}]), which must be < ly = {}",
                    num(2.0 * half_height),
                    num(p[0]),
                    num(p[1]),
                    num(p[2]),
                    num(ly)
                ),
            );
            return;
        }
        let bottom = (y + ly / 2.0) - half_height;
        let top = (ly / 2.0 - y) - half_height;
        if bottom <= 0.0 {
            self.push(
                pointer,
                format!(
                    "particle {i} crosses the bottom wall at t = 0: gap = {} (centre y = {}, half-height along y = {}); it needs y > {}",
                    num(bottom),
                    num(y),
                    num(half_height),
                    num(-ly / 2.0 + half_height)
                ),
            );
        } else if top <= 0.0 {
            self.push(
                pointer,
                format!(
                    "particle {i} crosses the top wall at t = 0: gap = {} (centre y = {}, half-height along y = {}); it needs y < {}",
                    num(top),
                    num(y),
                    num(half_height),
                    num(ly / 2.0 - half_height)
                ),
            );
        }
    }

    /// A particle longer than the period overlaps its own periodic image. Two copies of a
    /// centred ellipsoid E shifted by t overlap iff t lies in 2E, i.e. iff the period is less
    /// than twice the radius of E along the axis.
    fn own_image(
        &mut self,
        base: &str,
        i: usize,
        a: f64,
        b: f64,
        p_axis: f64,
        axis: &str,
        field: &str,
        period: f64,
    ) {
        let c2 = p_axis * p_axis;
        let radius = 1.0 / (c2 / (a * a) + (1.0 - c2) / (b * b)).sqrt();
        let length = 2.0 * radius;
        self.check(base, length < period, || {
            format!(
                "particle {i} overlaps its own periodic image along {axis}: its length along {axis} is {}, which must be < {field} = {}",
                num(length),
                num(period)
            )
        });
    }

    fn random_particles(
        &mut self,
        random: &RandomParticles,
        domain: &crate::case::Domain,
        ly_ok: bool,
    ) -> (bool, bool) {
        let base = "/random_particles";
        let count = random.count;
        let count_ok = self.check(
            "/random_particles/count",
            (1..=MAX_RANDOM_PARTICLES).contains(&count),
            || format!("count must be between 1 and {MAX_RANDOM_PARTICLES}; got {count}"),
        );
        let shape_ok = self.shape(base, random.a, random.b);
        if shape_ok && ly_ok {
            let b = random.b;
            self.check("/random_particles/b", 2.0 * b < domain.ly, || {
                format!(
                    "random particles do not fit between the walls in any orientation: 2 b = {} must be < ly = {}",
                    num(2.0 * b),
                    num(domain.ly)
                )
            });
        }
        // TOML integers are signed 64-bit: keep every valid case expressible in both formats.
        let seed = random.seed;
        self.check(
            "/random_particles/seed",
            i64::try_from(seed).is_ok(),
            || format!("seed must be between 0 and {}; got {seed}", i64::MAX),
        );
        (count_ok, shape_ok)
    }

    fn volume_fraction(
        &mut self,
        domain: &crate::case::Domain,
        particles: &[Particle],
        random: Option<&RandomParticles>,
    ) {
        let volume = domain.lx * domain.ly * domain.lz;
        let explicit: f64 = particles
            .iter()
            .map(|p| spheroid_volume(p.a, p.b))
            .sum::<f64>()
            / volume;
        let random_fraction = random.map_or(0.0, |r| {
            f64::from(r.count) * spheroid_volume(r.a, r.b) / volume
        });
        let total = explicit + random_fraction;
        let pointer = if random.is_some() {
            "/random_particles/count"
        } else {
            "/particles"
        };
        self.check(pointer, total < MAX_VOLUME_FRACTION, || {
            format!(
                "the total particle volume fraction must be < 0.3; got {total:.4} (explicit particles {explicit:.4}, random particles {random_fraction:.4}; each particle occupies 4/3 pi a b^2 of the box lx ly lz = {})",
                num(volume)
            )
        });
    }
}

/// The unit vector along `v`, or `None` for the zero vector. Scales first, so tiny or huge
/// components neither underflow nor overflow.
fn normalise(v: [f64; 3]) -> Option<[f64; 3]> {
    let scale = v.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    if scale == 0.0 {
        return None;
    }
    let w = v.map(|x| x / scale);
    let norm = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    Some(w.map(|x| x / norm))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalise_handles_tiny_and_zero_vectors() {
        assert_eq!(normalise([0.0, 0.0, 0.0]), None);
        let n = normalise([1e-200, 0.0, 1e-200]).unwrap();
        assert!((n[0] - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-15);
        assert_eq!(normalise([0.0, -3.0, 0.0]), Some([0.0, -1.0, 0.0]));
    }

    fn resolved(toml: &str) -> ResolvedCase {
        crate::Case::from_toml_str(toml)
            .unwrap()
            .validate()
            .unwrap()
    }

    #[test]
    fn an_extension_moves_t_end_and_fixes_dt_only() {
        let case = resolved(
            "[flow]\nre = 0.5\n[fluid]\nmodel = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091\n[numerics]\ncells = 16\n[run]\nt_end = 2.0\nsample_every = 0.5\n",
        );
        let longer = case.extended(5.0, 0.003).unwrap();
        assert_eq!(longer.t_end, 5.0);
        assert_eq!(longer.dt, TimeStep::Fixed(0.003));
        // everything else as it was, defaults included
        let back = ResolvedCase {
            t_end: case.t_end,
            dt: case.dt,
            ..longer.clone()
        };
        assert_eq!(back, case);
        assert_ne!(longer.hash(), case.hash());
    }

    #[test]
    fn an_extension_is_refused_with_every_limit_it_breaks() {
        let case = resolved(
            "[flow]\nre = 0.5\n[fluid]\nmodel = \"newtonian\"\n[numerics]\ncells = 16\n[run]\nt_end = 2.0\nsample_every = 0.001\n",
        );
        let pointers = |r: Result<ResolvedCase, Vec<Problem>>| -> Vec<String> {
            r.unwrap_err().into_iter().map(|p| p.pointer).collect()
        };
        // not later than the run it continues
        assert_eq!(pointers(case.extended(2.0, 0.01)), ["/run/t_end"]);
        assert_eq!(pointers(case.extended(1.0, 0.01)), ["/run/t_end"]);
        // not a usable t_end at all
        assert_eq!(pointers(case.extended(f64::NAN, 0.01)), ["/run/t_end"]);
        // more samples than allowed at the run's sample_every
        assert_eq!(pointers(case.extended(200.0, 0.01)), ["/run/sample_every"]);
        // more steps than allowed at the run's step, a step that is no number
        assert_eq!(pointers(case.extended(50.0, 1e-6)), ["/numerics/dt"]);
        assert_eq!(pointers(case.extended(50.0, -1.0)), ["/numerics/dt"]);
    }

    #[test]
    fn spheroid_volume_of_a_unit_sphere() {
        assert!((spheroid_volume(1.0, 1.0) - 4.0 / 3.0 * PI).abs() < 1e-15);
    }
}
