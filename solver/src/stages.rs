//! The stages of one step, as data: [`STAGES`] lists them in the order [`crate::Model::step`]
//! runs them (solver.md §2.3), each with the ingredient it needs ([`Needs`]). The one table
//! drives the step (the model runs the stages of its scene, [`selected`], in table order), the
//! plan ([`crate::Plan::stages`] names each stage that runs, and no other) and the profile
//! ([`crate::StageTimes`] holds one clock per stage, indexed by [`Stage::index`]).

use serde::{Deserialize, Serialize};

use crate::model::Scene;
use crate::particles::Motion;

/// One stage of the step (in step order: the order of [`STAGES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// §2.3 step 2: spread the multipliers `fⁿ` at the nodes' positions at `tⁿ`.
    Spread,
    /// Steps 1 and 3a: the explicit terms `Gⁿ` and the Helmholtz right-hand sides (with the
    /// spread forcing); `Gⁿ` then becomes the AB2 history `Gⁿ⁻¹`.
    Explicit,
    /// Step 3b: the Crank–Nicolson (first steps: backward Euler) Helmholtz solves, `ũ`.
    Helmholtz,
    /// Step 3c, pressure: `∇²φ = ∇·ũ/Δt`, `p += φ − β∇²φ`.
    Pressure,
    /// Step 3c, projection: `u* = ũ − Δt∇φ`.
    Projection,
    /// Step 4 without collisions: interpolate `u*` at the nodes and project `u* − Δt fⁿ` onto
    /// rigid motions (eqs. 9–10).
    RigidProjection,
    /// The pairs of particles that may come within the contact's reach over the step: a cell
    /// list, periodic images in x and z (`particles/pairs.rs`).
    PairSearch,
    /// Step 4's collision impulse `Δt F_c`, `Δt T_c`: the DEM contact of the free particles
    /// with the walls and with each other, sub-stepped (solver.md §5.3–5.4;
    /// `particles/contact.rs`).
    Contact,
    /// Steps 5–6: the new multiplier (eq. 11) and the velocity correction (eq. 12).
    Correction,
    /// Step 7: the conformation tensor with `uⁿ⁺¹` (eq. 15).
    Conformation,
    /// Step 8: centres and quaternions to `tⁿ⁺¹` with the mean of `Uⁿ` and `Uⁿ⁺¹`.
    Kinematics,
}

/// What a stage needs to run at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Needs {
    /// Every model runs it.
    Always,
    /// A viscoelastic fluid (a conformation tensor).
    Polymer,
    /// At least one particle.
    Particles,
    /// At least one free particle (one that translates).
    FreeParticle,
    /// At least two particles, one of them free.
    Pairs,
}

/// One row of [`STAGES`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageInfo {
    /// The stage.
    pub stage: Stage,
    /// Short name (profiles, `shearflow bench --profile`).
    pub name: &'static str,
    /// What it computes (the plan's line, completed there by what the scene adds).
    pub description: &'static str,
    /// When it runs.
    pub needs: Needs,
}

/// Number of stages.
pub const STAGE_COUNT: usize = 11;

/// Every stage, in step order; `STAGES[s.index()].stage == s`.
pub const STAGES: [StageInfo; STAGE_COUNT] = [
    StageInfo {
        stage: Stage::Spread,
        name: "spread multipliers",
        description: "particles: spread the multipliers f^n onto the grid",
        needs: Needs::Particles,
    },
    StageInfo {
        stage: Stage::Explicit,
        name: "explicit terms + right-hand sides",
        description: "explicit terms and CN/AB2 right-hand sides",
        needs: Needs::Always,
    },
    StageInfo {
        stage: Stage::Helmholtz,
        name: "Helmholtz solves (3)",
        description: "Crank-Nicolson Helmholtz solves for u, v, w (FFT x,z + tridiagonal y)",
        needs: Needs::Always,
    },
    StageInfo {
        stage: Stage::Pressure,
        name: "divergence + Poisson solve + pressure",
        description: "pressure Poisson solve and pressure update",
        needs: Needs::Always,
    },
    StageInfo {
        stage: Stage::Projection,
        name: "projection",
        description: "projection u* = u~ - dt grad phi",
        needs: Needs::Always,
    },
    StageInfo {
        stage: Stage::RigidProjection,
        name: "rigid-body projection",
        description: "particles: interpolate u* at the nodes, rigid-body projection of u* - dt f (eqs. 9-10)",
        needs: Needs::Particles,
    },
    StageInfo {
        stage: Stage::PairSearch,
        name: "pair search",
        description: "particles: pair search (cell list, periodic images in x and z) for the pairs within reach over the step",
        needs: Needs::Pairs,
    },
    StageInfo {
        stage: Stage::Contact,
        name: "contact",
        description: "particles: DEM contact of the free particles with the walls and each other (Hertz normal force + damping, Mindlin tangential spring with a Coulomb limit), sub-stepped",
        needs: Needs::FreeParticle,
    },
    StageInfo {
        stage: Stage::Correction,
        name: "multiplier + velocity correction",
        description: "particles: new multiplier (eq. 11), velocity correction (eq. 12)",
        needs: Needs::Particles,
    },
    StageInfo {
        stage: Stage::Conformation,
        name: "conformation update",
        description: "conformation: MUSCL convection, upper-convected stretching, implicit relaxation",
        needs: Needs::Polymer,
    },
    StageInfo {
        stage: Stage::Kinematics,
        name: "kinematics",
        description: "particles: kinematics (centres and quaternions with the mean of U^n and U^n+1)",
        needs: Needs::Particles,
    },
];

impl Stage {
    /// Every stage, in step order.
    pub const ALL: [Stage; STAGE_COUNT] = [
        Stage::Spread,
        Stage::Explicit,
        Stage::Helmholtz,
        Stage::Pressure,
        Stage::Projection,
        Stage::RigidProjection,
        Stage::PairSearch,
        Stage::Contact,
        Stage::Correction,
        Stage::Conformation,
        Stage::Kinematics,
    ];

    /// Its position in [`STAGES`] (and in [`crate::StageTimes::seconds`]).
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Its row of [`STAGES`].
    pub const fn info(self) -> &'static StageInfo {
        &STAGES[self.index()]
    }

    /// Its short name.
    pub const fn name(self) -> &'static str {
        self.info().name
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::fmt::Display for StageInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name)
    }
}

impl Needs {
    /// Whether a model with (`polymer`) or without a conformation tensor and this scene has
    /// what it needs.
    pub fn met(self, polymer: bool, scene: &Scene) -> bool {
        match self {
            Needs::Always => true,
            Needs::Polymer => polymer,
            Needs::Particles => !scene.particles.is_empty(),
            Needs::FreeParticle => scene.particles.iter().any(|p| p.motion == Motion::Free),
            Needs::Pairs => {
                scene.particles.len() > 1
                    && scene.particles.iter().any(|p| p.motion == Motion::Free)
            }
        }
    }
}

/// The stages a model runs, in step order: those of [`STAGES`] whose needs the fluid (with or
/// without a `polymer`) and the scene meet.
pub fn selected(polymer: bool, scene: &Scene) -> Vec<Stage> {
    STAGES
        .iter()
        .filter(|s| s.needs.met(polymer, scene))
        .map(|s| s.stage)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::particles::{ParticleSpec, WallContact};

    #[test]
    fn the_table_is_in_step_order_and_indexed_by_stage() {
        for (n, (info, stage)) in STAGES.iter().zip(Stage::ALL).enumerate() {
            assert_eq!(info.stage, stage);
            assert_eq!(stage.index(), n);
            assert_eq!(stage.info(), info);
        }
        assert!(Stage::ALL.windows(2).all(|w| w[0] < w[1]));
        let mut names: Vec<_> = STAGES.iter().map(|s| s.name).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), STAGE_COUNT, "names are unique");
    }

    fn scene(motions: &[Motion]) -> Scene {
        Scene {
            particles: motions
                .iter()
                .map(|&motion| ParticleSpec {
                    a: 0.1,
                    b: 0.05,
                    position: [0.5, 0.0, 0.5],
                    axis: [1.0, 0.0, 0.0],
                    motion,
                    density_ratio: 1.0,
                })
                .collect(),
            spacing: 1.0,
            contact: WallContact::default(),
            kernel: Default::default(),
        }
    }

    #[test]
    fn each_scene_runs_the_stages_it_needs() {
        use Stage::*;
        let fluid = [Explicit, Helmholtz, Pressure, Projection];
        assert_eq!(selected(false, &Scene::default()), fluid);
        assert_eq!(
            selected(true, &Scene::default()),
            [Explicit, Helmholtz, Pressure, Projection, Conformation]
        );
        let particle = [
            Spread,
            Explicit,
            Helmholtz,
            Pressure,
            Projection,
            RigidProjection,
            Correction,
            Kinematics,
        ];
        for motion in [Motion::Fixed, Motion::FixedCenter] {
            assert_eq!(selected(false, &scene(&[motion])), particle);
            // two held particles never meet: no pair search, no contact
            assert_eq!(selected(false, &scene(&[motion, motion])), particle);
        }
        let one_free = selected(true, &scene(&[Motion::Free]));
        assert!(one_free.contains(&Contact) && !one_free.contains(&PairSearch));
        assert_eq!(
            selected(true, &scene(&[Motion::Fixed, Motion::Free])),
            Stage::ALL
        );
    }

    /// The step runs the stages its plan lists, each once per step, and no other.
    #[test]
    fn the_step_runs_what_the_plan_lists() {
        use crate::{Fluid, Grid, InitialFlow, Model, ModelConfig, Polymer};
        let cfg = |polymer| ModelConfig {
            grid: Grid::new(8, 8, 8, 1.0 / 8.0),
            fluid: match polymer {
                true => Fluid {
                    re: 0.5,
                    eta_r: 0.091,
                    polymer: Some(Polymer {
                        de: 1.0,
                        alpha: 0.2,
                    }),
                },
                false => Fluid::newtonian(0.5),
            },
            initial: InitialFlow::Couette,
            dt: 1e-3,
            conformation: Default::default(),
            formulation: Default::default(),
        };
        let mut fixed_center = scene(&[Motion::FixedCenter]);
        fixed_center.particles[0].b = 0.125;
        fixed_center.particles[0].a = 0.25;
        let mut free = fixed_center.clone();
        free.particles[0].motion = Motion::Free;
        // two free particles on a collision course: the pair search runs and finds them
        let mut pair = free.clone();
        pair.particles[0].position = [0.5, -0.13, 0.5];
        pair.particles.push(ParticleSpec {
            position: [0.5, 0.13, 0.5],
            ..pair.particles[0]
        });
        for polymer in [false, true] {
            for scene in [
                Scene::default(),
                fixed_center.clone(),
                free.clone(),
                pair.clone(),
            ] {
                let mut model = Model::with_scene(cfg(polymer), &scene).unwrap();
                let planned = cfg(polymer).plan_scene(&scene).unwrap().stage_list();
                assert_eq!(model.plan().stage_list(), planned);
                model.enable_profiling();
                for _ in 0..3 {
                    model.step();
                }
                let times = model.stage_times().unwrap();
                let ran: Vec<Stage> = Stage::ALL
                    .into_iter()
                    .filter(|s| times.runs[s.index()] > 0)
                    .collect();
                assert_eq!(ran, planned);
                assert!(ran.iter().all(|s| times.runs[s.index()] == 3));
            }
        }
    }
}
