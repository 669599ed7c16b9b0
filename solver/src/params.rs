//! What a model is made of: fluid, grid, start, time step; the time-step limits of solver.md §8.

use serde::{Deserialize, Serialize};

use crate::grid::Grid;

/// Wall speed of the top wall (`+½`) in units of `U_c`; the bottom wall moves at `−½`.
pub const WALL_SPEED: f64 = 0.5;

/// The polymer part of a viscoelastic fluid (paper eq. 6).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Polymer {
    /// Deborah number `λ U_c / H`.
    pub de: f64,
    /// Giesekus mobility; 0 is Oldroyd-B (the quadratic term is then skipped).
    pub alpha: f64,
}

/// The fluid: Newtonian when `polymer` is `None` (then `eta_r` must be 1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Fluid {
    /// Reynolds number `ρ U_c H / η₀`.
    pub re: f64,
    /// Solvent viscosity ratio `η_s / η₀`.
    pub eta_r: f64,
    /// Polymer, if any.
    pub polymer: Option<Polymer>,
}

impl Fluid {
    /// A Newtonian fluid of viscosity `η₀`.
    pub fn newtonian(re: f64) -> Self {
        Self {
            re,
            eta_r: 1.0,
            polymer: None,
        }
    }

    /// Name of the constitutive model.
    pub fn model_name(&self) -> &'static str {
        match self.polymer {
            None => "newtonian",
            Some(p) if p.alpha == 0.0 => "oldroyd-b",
            Some(_) => "giesekus",
        }
    }
}

/// Initial state of the fluid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InitialFlow {
    /// `u = y`, `B = I` (pre-sheared velocity, unstressed polymer).
    Couette,
    /// `u = 0`, `B = I`; the walls start impulsively.
    Rest,
}

/// Everything [`crate::Model::new`] needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// The grid.
    pub grid: Grid,
    /// The fluid.
    pub fluid: Fluid,
    /// The start.
    pub initial: InitialFlow,
    /// Time step.
    pub dt: f64,
}

/// Which constraint sets the largest stable time step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Limit {
    /// Advective CFL of the AB2 convection, `Δt Σ|u_i| / h`.
    Advective,
    /// Explicit polymer stress: elastic shear waves, `c Δt / h` with
    /// `c = √((1 − η_r) B_xx / (Re De))`.
    ElasticWave,
    /// Explicit Giesekus term, `Δt α |B − I| / De`.
    GiesekusTerm,
    /// Direct-forcing coupling: the multiplier `fⁿ` enters the implicit viscous predictor and
    /// diffuses `√(ν_s Δt)` out of the particle, so `ν_s Δt / h²` (with `ν_s = η_r / Re`) is
    /// bounded. An accuracy limit, measured (docs/verification.md), not a stability one.
    ParticleCoupling,
}

impl std::fmt::Display for Limit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Limit::Advective => "advective CFL",
            Limit::ElasticWave => "elastic shear wave",
            Limit::GiesekusTerm => "explicit Giesekus term",
            Limit::ParticleCoupling => "particle coupling (nu_s dt/h^2)",
        })
    }
}

/// One time-step limit: the step at which the scheme is expected to go unstable.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLimit {
    /// The constraint.
    pub limit: Limit,
    /// Largest stable step it allows (no safety factor).
    pub dt_max: f64,
}

/// Safety factor applied by `dt = "auto"` to the smallest limit.
pub const AUTO_SAFETY: f64 = 0.5;
/// Critical advective CFL number `Δt Σ|u_i| / h` of AB2 with central differences.
pub const CFL_CRITICAL: f64 = 0.5;
/// Critical `c Δt / h` of the explicit polymer stress (von Neumann analysis, solver.md §8.1).
pub const ELASTIC_CRITICAL: f64 = 0.7;

/// Largest `ν_s Δt / h²` of the direct-forcing coupling: above it the orbit constant of an
/// out-of-plane Jeffery orbit drifts more than 10 % per period (measured at 32 cells; at the
/// advective step, `ν_s Δt/h² = 160`, the orbit is lost). `dt = "auto"` takes half, where the
/// drift is under 5 % (docs/verification.md).
pub const COUPLING_CRITICAL: f64 = 10.0;

/// The coupling limit of a scene with particles: `Δt ≤ COUPLING_CRITICAL h² / ν_s`.
pub fn coupling_limit(grid: &Grid, fluid: &Fluid) -> StepLimit {
    StepLimit {
        limit: Limit::ParticleCoupling,
        dt_max: COUPLING_CRITICAL * grid.h * grid.h * fluid.re / fluid.eta_r,
    }
}

/// Steady `B_xx` of simple shear at Weissenberg number `wi` (solver.md §7.5).
pub fn steady_bxx(alpha: f64, wi: f64) -> f64 {
    if wi == 0.0 {
        return 1.0;
    }
    if alpha == 0.0 {
        return 1.0 + 2.0 * wi * wi;
    }
    let c = steady_conformation(alpha, wi);
    1.0 + c[0]
}

/// Steady `C = B − I` of Giesekus simple shear, `[C_xx, C_yy, C_xy]` (closed form, solver.md §7.5).
pub fn steady_conformation(alpha: f64, wi: f64) -> [f64; 3] {
    if alpha == 0.0 {
        return [2.0 * wi * wi, 0.0, wi];
    }
    let q = 8.0 * alpha * (1.0 - alpha) * wi * wi;
    let lam2 = ((1.0 + 16.0 * alpha * (1.0 - alpha) * wi * wi).sqrt() - 1.0) / q;
    let lam = lam2.sqrt();
    let f = (1.0 - lam) / (1.0 + (1.0 - 2.0 * alpha) * lam);
    let cxy = wi * (1.0 - f) * (1.0 - f) / (1.0 + (1.0 - 2.0 * alpha) * f);
    let cyy = -f;
    let n1 = 2.0 * f * (1.0 - alpha * f) / (alpha * (1.0 - f));
    [cyy + n1, cyy, cxy]
}

/// The time-step limits of a fluid on a grid, smallest first.
pub fn step_limits(grid: &Grid, fluid: &Fluid) -> Vec<StepLimit> {
    let h = grid.h;
    let shear = 2.0 * WALL_SPEED / grid.ly();
    // The fastest fluid moves with the walls; Σ|u_i| allows for disturbances of that size.
    let mut limits = vec![StepLimit {
        limit: Limit::Advective,
        dt_max: CFL_CRITICAL * h / WALL_SPEED,
    }];
    if let Some(p) = fluid.polymer {
        let wi = p.de * shear;
        let bxx = steady_bxx(p.alpha, wi).max(1.0);
        let c = ((1.0 - fluid.eta_r) * bxx / (fluid.re * p.de)).sqrt();
        if c > 0.0 {
            limits.push(StepLimit {
                limit: Limit::ElasticWave,
                dt_max: ELASTIC_CRITICAL * h / c,
            });
        }
        if p.alpha > 0.0 {
            let cmax = bxx - 1.0;
            if cmax > 0.0 {
                limits.push(StepLimit {
                    limit: Limit::GiesekusTerm,
                    dt_max: p.de / (p.alpha * cmax),
                });
            }
        }
    }
    limits.sort_by(|a, b| a.dt_max.total_cmp(&b.dt_max));
    limits
}

/// The step `dt = "auto"` takes: the smallest limit times [`AUTO_SAFETY`], and which limit it is.
pub fn auto_dt(grid: &Grid, fluid: &Fluid) -> StepLimit {
    let binding = step_limits(grid, fluid)[0];
    StepLimit {
        limit: binding.limit,
        dt_max: binding.dt_max * AUTO_SAFETY,
    }
}
