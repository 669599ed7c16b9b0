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
    /// The arithmetic of the conformation update (not used without a polymer).
    #[serde(default)]
    pub conformation: ConformationArithmetic,
    /// The variable the polymer's constitutive equation is solved for (not used without a
    /// polymer). Left out of the serialized form when it is the default.
    #[serde(default, skip_serializing_if = "Formulation::is_default")]
    pub formulation: Formulation,
}

/// The variable the constitutive equation is solved for (docs/accuracy.md,
/// "Log-conformation"). Oldroyd-B is Giesekus with `α = 0` in either.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Formulation {
    /// `C = B − I`, the paper's semi-implicit eq. 15 ([`crate::conformation`]; the default).
    #[default]
    Conformation,
    /// `Ψ = log B` (Fattal & Kupferman): `B = exp Ψ` is positive definite by construction;
    /// `C = B − I` is recovered from it for the stress ([`crate::logconf`]). `f64` only.
    Log,
}

impl Formulation {
    /// The name as written in a case (`"log"`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Conformation => "conformation",
            Self::Log => "log",
        }
    }

    /// Whether this is the default, [`Formulation::Conformation`].
    pub fn is_default(&self) -> bool {
        *self == Self::Conformation
    }
}

impl std::fmt::Display for Formulation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The arithmetic of the conformation update (docs/accuracy.md, "Conformation arithmetic").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConformationArithmetic {
    /// Everything in `f64` (the default).
    #[default]
    F64,
    /// The fluxes, the velocity gradient and the rate in `f32`, on `f32` copies of `Cⁿ` and of
    /// the velocity (eight AVX2 lanes instead of four); `C` itself is accumulated and stored in
    /// `f64`, so only each step's increment carries `f32` rounding.
    F32,
}

/// Which constraint sets the largest time step (all are stability limits but the particle
/// coupling, an accuracy limit).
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

impl Limit {
    /// Whether a step above the limit is expected to go unstable (the fluid's limits) rather
    /// than only to lose accuracy ([`Limit::ParticleCoupling`]): the planner refuses a fixed
    /// step above a stability limit and warns about one above an accuracy limit.
    pub fn is_stability(self) -> bool {
        !matches!(self, Limit::ParticleCoupling)
    }
}

/// One time-step limit: the step at which the scheme is expected to go unstable, or for an
/// accuracy limit ([`Limit::is_stability`] false) to lose the accuracy measured for it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLimit {
    /// The constraint.
    pub limit: Limit,
    /// Largest step it allows (no safety factor): stable, or for an accuracy limit accurate to
    /// what was measured.
    pub dt_max: f64,
}

/// Safety factor applied by `dt = "auto"` to the smallest limit.
pub const AUTO_SAFETY: f64 = 0.5;
/// Critical advective CFL number `Δt Σ|u_i| / h` of AB2 with central differences.
pub const CFL_CRITICAL: f64 = 0.5;
/// Critical `c Δt / h` of the explicit polymer stress (von Neumann analysis, solver.md §8.1).
pub const ELASTIC_CRITICAL: f64 = 0.7;

/// Accuracy bound on `ν_s Δt / h²` of the direct-forcing coupling: above it the orbit constant
/// of an out-of-plane Jeffery orbit drifts more than 10 % per period (measured at 32 cells,
/// [`COUPLING_DRIFT`]; at the advective step, `ν_s Δt/h² = 160`, the orbit is lost).
/// `dt = "auto"` takes half, where the drift is under 5 % (docs/verification.md). A fixed step
/// above it runs, with a warning in the plan that quotes [`coupling_accuracy`].
pub const COUPLING_CRITICAL: f64 = 10.0;

/// The coupling limit of a scene with particles: `Δt ≤ COUPLING_CRITICAL h² / ν_s`.
pub fn coupling_limit(grid: &Grid, fluid: &Fluid) -> StepLimit {
    StepLimit {
        limit: Limit::ParticleCoupling,
        dt_max: COUPLING_CRITICAL * grid.h * grid.h * fluid.re / fluid.eta_r,
    }
}

/// `ν_s Δt / h²` of a step on a grid, with `ν_s = η_r / Re`: the number the coupling limit
/// bounds.
pub fn coupling_ratio(grid: &Grid, fluid: &Fluid, dt: f64) -> f64 {
    fluid.eta_r / fluid.re * dt / (grid.h * grid.h)
}

/// One measured drift of the orbit constant against `ν_s Δt / h²`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CouplingDrift {
    /// `ν_s Δt / h²` of the run.
    pub ratio: f64,
    /// Its Reynolds number.
    pub re: f64,
    /// Relative change of Jeffery's orbit constant C over one orbit (`C₁/C₀ − 1`); `None`
    /// where the orbit was lost (the axis stalled).
    pub drift: Option<f64>,
}

impl std::fmt::Display for CouplingDrift {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.drift {
            Some(d) => write!(f, "{:+.1} %", d * 100.0)?,
            None => f.write_str("orbit lost")?,
        }
        write!(f, " at nu_s dt/h^2 = {}", self.ratio)?;
        if self.re != 0.5 {
            write!(f, " (Re = {})", self.re)?;
        }
        Ok(())
    }
}

/// The drift of Jeffery's orbit constant C over one orbit against `ν_s Δt / h²`, ratio
/// ascending: the table of docs/verification.md ("An orbit out of the flow–gradient plane,
/// and the particle-coupling time-step limit"). Each row is one `shearflow run` of the
/// centre-fixed a = 0.125, b = 0.05 spheroid from p0 = (0, 0.31, 0.95), Newtonian, 32 cells
/// (b = 1.6 h), with a fixed Δt, C after one orbit from `validation/orbit_constant.py`; Re = 0.5
/// unless `re` says otherwise. As Δt → 0 the drift settles at about +8 % (a spatial error of
/// the 32-cell particle); the coupling's own error is negative and grows with the ratio.
pub const COUPLING_DRIFT: &[CouplingDrift] = &[
    CouplingDrift {
        ratio: 2.5,
        re: 0.5,
        drift: Some(0.077),
    },
    CouplingDrift {
        ratio: 4.55,
        re: 0.5,
        drift: Some(0.052),
    },
    CouplingDrift {
        ratio: 5.0,
        re: 0.5,
        drift: Some(0.044),
    },
    CouplingDrift {
        ratio: 10.0,
        re: 0.5,
        drift: Some(-0.117),
    },
    CouplingDrift {
        ratio: 16.4,
        re: 0.5,
        drift: Some(-0.311),
    },
    CouplingDrift {
        ratio: 20.0,
        re: 0.5,
        drift: Some(-0.406),
    },
    CouplingDrift {
        ratio: 160.0,
        re: 0.1,
        drift: None,
    },
];

/// What the measured rows of [`COUPLING_DRIFT`] say about a ratio `ν_s Δt / h²`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CouplingAccuracy {
    /// A row was measured at this ratio (within 1 % of it).
    Measured(CouplingDrift),
    /// Between two measured rows (no number is interpolated).
    Between(CouplingDrift, CouplingDrift),
    /// Below the smallest measured ratio.
    Below(CouplingDrift),
    /// Above the largest measured ratio.
    Above(CouplingDrift),
}

impl std::fmt::Display for CouplingAccuracy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CouplingAccuracy::Measured(r) => write!(f, "{r} (measured at this ratio)"),
            CouplingAccuracy::Between(lo, hi) => write!(
                f,
                "not measured at this ratio: {lo} and {hi} (the measured rows around it)"
            ),
            CouplingAccuracy::Below(r) => {
                write!(f, "not measured at this ratio: {r} (the smallest measured)")
            }
            CouplingAccuracy::Above(r) => {
                write!(f, "not measured at this ratio: {r} (the largest measured)")
            }
        }
    }
}

/// The measured drift at `ratio` (`ν_s Δt / h²`), or the measured rows around it.
pub fn coupling_accuracy(ratio: f64) -> CouplingAccuracy {
    let rows = COUPLING_DRIFT;
    if let Some(r) = rows.iter().find(|r| (ratio / r.ratio - 1.0).abs() <= 0.01) {
        return CouplingAccuracy::Measured(*r);
    }
    match rows.iter().position(|r| r.ratio > ratio) {
        Some(0) => CouplingAccuracy::Below(rows[0]),
        Some(i) => CouplingAccuracy::Between(rows[i - 1], rows[i]),
        None => CouplingAccuracy::Above(rows[rows.len() - 1]),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_coupling_rows_are_ascending_and_each_is_found_at_its_ratio() {
        for w in COUPLING_DRIFT.windows(2) {
            assert!(w[0].ratio < w[1].ratio);
        }
        for r in COUPLING_DRIFT {
            assert_eq!(coupling_accuracy(r.ratio), CouplingAccuracy::Measured(*r));
            assert_eq!(
                coupling_accuracy(r.ratio * 1.005),
                CouplingAccuracy::Measured(*r)
            );
        }
    }

    #[test]
    fn a_ratio_between_rows_names_both_and_no_number_of_its_own() {
        let CouplingAccuracy::Between(lo, hi) = coupling_accuracy(12.0) else {
            panic!("12 lies between measured rows");
        };
        assert_eq!((lo.ratio, hi.ratio), (10.0, 16.4));
        let text = coupling_accuracy(12.0).to_string();
        assert!(text.contains("-11.7 % at nu_s dt/h^2 = 10"), "{text}");
        assert!(matches!(coupling_accuracy(1.0), CouplingAccuracy::Below(_)));
        let above = coupling_accuracy(500.0).to_string();
        assert!(
            above.contains("orbit lost at nu_s dt/h^2 = 160 (Re = 0.1)"),
            "{above}"
        );
    }

    #[test]
    fn the_papers_newtonian_step_has_the_measured_ratio() {
        // h = H/128, Δt = 5e-4, Re = 0.5: ν_s Δt/h² = 2 · 5e-4 · 128² = 16.384.
        let grid = Grid::new(4, 128, 4, 1.0 / 128.0);
        let ratio = coupling_ratio(&grid, &Fluid::newtonian(0.5), 5e-4);
        assert!((ratio - 16.384).abs() < 1e-9);
        assert!(matches!(
            coupling_accuracy(ratio),
            CouplingAccuracy::Measured(CouplingDrift { ratio: 16.4, .. })
        ));
    }
}
