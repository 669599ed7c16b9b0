//! The particle stages of the DF/FD step (solver.md §2.3 steps 2, 4–6 and 8), for neutrally
//! buoyant particles (ρ_r = 1, the paper's cases) and heavier ones; the wall contact between
//! steps 4 and 5 is its own stage in [`super::contact`].
//!
//! Per step, with the nodes at their positions at `tⁿ` ([`crate::Stage`] names each):
//! 1. [`Particles::spread_multiplier`] (`Spread`): `f_Eⁿ = Σ_l f_lⁿ ΔV_l δ_h(x − X_lⁿ)`,
//!    added by the model to the fluid predictor.
//! 2. after the projection, [`Particles::project_rigid`] (`RigidProjection`): interpolate `u*`
//!    at the nodes and project `u* − Δt fⁿ` onto rigid motions;
//!    [`Particles::pair_search`] (`PairSearch`, with two particles or more) finds the pairs
//!    that may meet over the step; [`Particles::contact`] (`Contact`) adds the impulse of the
//!    wall and pair contacts, sub-stepped at Δt/10 or finer; [`Particles::correct`]
//!    (`Correction`): the new multiplier (eq. 11) and the velocity correction (eq. 12).
//!    [`Particles::enforce_rigid_motion`] runs the four.
//! 3. [`Particles::advance`] (`Kinematics`): `Xⁿ⁺¹ = Xⁿ + Δt(Uⁿ + Uⁿ⁺¹)/2` (wrapped in x and
//!    z) and the orientation rotated by the mean angular velocity (an exact quaternion
//!    increment); `Uⁿ` is [`ParticleState::previous`], kept in the state by the correction.
//!
//! `fixed-center` particles keep `U = 0` (no translation is integrated); `fixed` ones keep
//! `U = ω = 0`; both are obstacles to the free particles in the contact stage.
//!
//! Every particle stage walks the particles one after the other in scene order (spreading
//! adds each particle's nodes into the forcing in that order; interpolation, projection and
//! correction are per particle): the results do not depend on the thread count.

use serde::{Deserialize, Serialize};

use super::contact::{Link, Member};
use super::linalg::{add, scale, sub};
use super::pairs::{PairSearch, PairState, Reach};
use super::{
    Component, Kernel, NodeSet, Quaternion, RigidBody, RigidMotion, Spheroid, Stencils, Vec3,
    WallContact,
};
use crate::grid::Grid;

/// How a particle may move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Motion {
    /// Translates and rotates.
    Free,
    /// Rotates; the centre is held.
    FixedCenter,
    /// Neither.
    Fixed,
}

/// One particle of a scene, as configured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParticleSpec {
    /// Semi-major axis `a` (along the symmetry axis).
    pub a: f64,
    /// Semi-minor axis `b`.
    pub b: f64,
    /// Centre at `t = 0`.
    pub position: Vec3,
    /// Unit symmetry axis at `t = 0`.
    pub axis: Vec3,
    /// Motion.
    pub motion: Motion,
    /// `ρ_p/ρ_f` (1: neutrally buoyant; the planner refuses ≤ ½).
    #[serde(default = "neutrally_buoyant")]
    pub density_ratio: f64,
}

fn neutrally_buoyant() -> f64 {
    1.0
}

/// Prognostic state of one particle (a checkpoint holds it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParticleState {
    /// Centre `X`.
    pub position: Vec3,
    /// Orientation.
    pub orientation: Quaternion,
    /// `U` and `ω` (space frame).
    pub motion: RigidMotion,
    /// Multiplier `f_l` per node (space frame), paper eq. 11.
    pub multiplier: Vec<Vec3>,
    /// Tangential spring `δ_t` of the contact with the bottom (`y = −ly/2`) and the top wall:
    /// the DEM contact history, zero while the contact is open.
    #[serde(default)]
    pub wall_springs: [Vec3; 2],
    /// `Uⁿ`, `ωⁿ`: the motion before the last correction, which the kinematics of the same
    /// step integrate with `motion` (`Uⁿ⁺¹`); zero before the first step.
    #[serde(default)]
    pub previous: RigidMotion,
}

/// Scratch of one particle, rebuilt on construction.
#[derive(Debug, Clone)]
pub(super) struct Work {
    pub(super) shape: Spheroid,
    nodes: NodeSet,
    dv: Vec<f64>,
    offsets: Vec<Vec3>,
    positions: Vec<Vec3>,
    stencils: Stencils,
    u_tilde: Vec<Vec3>,
    g: Vec<Vec3>,
    delta: Vec<Vec3>,
    /// The discrete volume and inertia of the last rigid-body projection (`None` for a
    /// `fixed` particle, which has none).
    pub(super) body: Option<RigidBody>,
    /// `Uⁿ⁺¹`, `ωⁿ⁺¹` as the projection and then the wall contact leave it, for the
    /// correction.
    pub(super) next: RigidMotion,
}

/// Everything the particles of a scene hold.
#[derive(Debug, Clone)]
pub struct Particles {
    pub(super) specs: Vec<ParticleSpec>,
    pub(super) contact: WallContact,
    pub(super) work: Vec<Work>,
    /// The pair search's reach of each particle and its cell list and candidates.
    pub(super) reach: Vec<Reach>,
    pub(super) search: PairSearch,
    /// Scratch of the contact stage: the histories being built, the clusters (union–find
    /// roots, whether each particle is in a pair), one cluster's members and pairs.
    pub(super) history: Vec<PairState>,
    pub(super) root: Vec<usize>,
    pub(super) linked: Vec<bool>,
    pub(super) members: Vec<Member>,
    pub(super) links: Vec<Link>,
    /// Pair gaps that fell back to the support planes.
    pub(super) fallbacks: u64,
}

/// One particle's sample: the columns of `particles.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParticleSample {
    /// Centre.
    pub position: Vec3,
    /// Unit axis `p`.
    pub axis: Vec3,
    /// Velocity `U`.
    pub velocity: Vec3,
    /// Angular velocity `ω`.
    pub omega: Vec3,
}

impl Particles {
    /// Builds the node sets of `specs` at node spacing `spacing · h`, transferred with
    /// `kernel`, and their initial states (at rest, zero multiplier).
    pub fn new(
        grid: &Grid,
        specs: &[ParticleSpec],
        spacing: f64,
        contact: WallContact,
        kernel: Kernel,
    ) -> Result<(Self, Vec<ParticleState>), super::GeometryError> {
        let mut work = Vec::with_capacity(specs.len());
        let mut states = Vec::with_capacity(specs.len());
        for spec in specs {
            let shape = Spheroid::new(spec.a, spec.b)?;
            let nodes = shape.nodes(spacing * grid.h)?;
            let n = nodes.len();
            let orientation =
                Quaternion::from_axis(spec.axis).ok_or(super::GeometryError::SemiAxes {
                    a: spec.a,
                    b: spec.b,
                })?;
            states.push(ParticleState {
                position: spec.position,
                orientation,
                motion: RigidMotion::default(),
                multiplier: vec![[0.0; 3]; n],
                wall_springs: [[0.0; 3]; 2],
                previous: RigidMotion::default(),
            });
            work.push(Work {
                shape,
                dv: nodes.weights(),
                nodes,
                offsets: Vec::with_capacity(n),
                positions: Vec::with_capacity(n),
                stencils: Stencils::empty(kernel),
                u_tilde: vec![[0.0; 3]; n],
                g: vec![[0.0; 3]; n],
                delta: vec![[0.0; 3]; n],
                body: None,
                next: RigidMotion::default(),
            });
        }
        Ok((
            Self {
                specs: specs.to_vec(),
                contact,
                work,
                reach: Vec::with_capacity(specs.len()),
                search: PairSearch::default(),
                history: Vec::new(),
                root: Vec::with_capacity(specs.len()),
                linked: Vec::with_capacity(specs.len()),
                members: Vec::with_capacity(specs.len()),
                links: Vec::new(),
                fallbacks: 0,
            },
            states,
        ))
    }

    /// Number of particles.
    pub fn len(&self) -> usize {
        self.specs.len()
    }

    /// Whether the scene has none.
    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Lagrangian nodes of each particle.
    pub fn node_counts(&self) -> Vec<usize> {
        self.work.iter().map(|w| w.nodes.len()).collect()
    }

    /// Bytes of the particle buffers for these node counts: per node the offset, the
    /// multiplier, five scratch vectors, the weight and three stencils of `kernel` (8, 27 or
    /// 64 points).
    pub fn estimate_bytes(nodes: &[usize], kernel: Kernel) -> usize {
        let per_node = 7 * 24 + 8 + 3 * kernel.stencil_bytes();
        nodes.iter().map(|n| n * per_node).sum()
    }

    /// Step 2: recomputes the stencils at the current node positions and spreads the
    /// multipliers into `(fu, fv, fw)` (which the caller zeroed).
    pub fn spread_multiplier(
        &mut self,
        grid: &Grid,
        states: &[ParticleState],
        fu: &mut [f64],
        fv: &mut [f64],
        fw: &mut [f64],
    ) {
        for (w, s) in self.work.iter_mut().zip(states) {
            w.nodes.offsets_space(&s.orientation, &mut w.offsets);
            w.positions.clear();
            w.positions
                .extend(w.offsets.iter().map(|&r| add(s.position, r)));
            w.stencils.update(grid, &w.positions);
            w.stencils.spread(grid, &s.multiplier, &w.dv, fu, fv, fw);
        }
    }

    /// The x-rows (`j · nz + k`, index divided by `nx`) that the last [`Self::spread_multiplier`]
    /// wrote to, per component `u, v, w`, sorted and without repeats, into `rows`: everywhere
    /// else the spread forcing is exactly zero, so the step clears and adds it on these rows
    /// only instead of on the whole fields.
    pub fn spread_rows(&self, nx: usize, rows: &mut [Vec<usize>; 3]) {
        for (c, comp) in [Component::U, Component::V, Component::W]
            .into_iter()
            .enumerate()
        {
            let out = &mut rows[c];
            out.clear();
            for w in &self.work {
                for l in 0..w.stencils.len() {
                    out.extend(w.stencils.get(l, comp).idx.iter().map(|&i| i / nx));
                }
            }
            out.sort_unstable();
            out.dedup();
        }
    }

    /// Steps 4–6 as [`crate::Model::step`] runs them: [`Self::project_rigid`],
    /// [`Self::pair_search`] (with two particles or more), [`Self::contact`] and
    /// [`Self::correct`], on `u*` in `u, v, w`, which end as `uⁿ⁺¹`; `pairs` are the pair
    /// histories ([`crate::State::pairs`]).
    #[allow(clippy::too_many_arguments)]
    pub fn enforce_rigid_motion(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &mut [ParticleState],
        pairs: &mut Vec<PairState>,
        u: &mut [f64],
        v: &mut [f64],
        w: &mut [f64],
    ) {
        self.project_rigid(grid, dt, states, u, v, w);
        if self.len() > 1 {
            self.pair_search(grid, dt, states);
        }
        self.contact(grid, dt, states, pairs);
        self.correct(grid, dt, states, u, v, w);
    }

    /// Step 4 without collisions: interpolates `u*` (in `u, v, w`) at the nodes and projects
    /// `u* − Δt fⁿ` onto the rigid motions each particle may take (eqs. 9–10; none for a
    /// `fixed` particle, no translation for a `fixed-center` one), for the wall contact and
    /// the correction.
    pub fn project_rigid(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &[ParticleState],
        u: &[f64],
        v: &[f64],
        w: &[f64],
    ) {
        for ((work, s), spec) in self.work.iter_mut().zip(states).zip(&self.specs) {
            work.stencils.interpolate(grid, u, v, w, &mut work.u_tilde);
            super::rigid::forcing_target(&work.u_tilde, &s.multiplier, dt, &mut work.g);
            work.body = None;
            work.next = match spec.motion {
                Motion::Fixed => RigidMotion::default(),
                Motion::Free | Motion::FixedCenter => {
                    let body = RigidBody::discrete(&work.offsets, &work.dv)
                        .expect("node sets have positive volume and inertia");
                    let rho = spec.density_ratio;
                    let mut m = if rho == 1.0 {
                        body.project(&work.offsets, &work.dv, &work.g, super::Impulse::default())
                    } else {
                        body.advance(
                            rho,
                            &s.motion,
                            dt,
                            &work.offsets,
                            &work.dv,
                            &work.g,
                            super::Impulse::default(),
                        )
                    };
                    if spec.motion == Motion::FixedCenter {
                        m.velocity = [0.0; 3];
                    }
                    work.body = Some(body);
                    m
                }
            };
        }
    }

    /// Steps 5–6: the new multiplier `f ← f + (U + ω×r − ũ)/Δt` (eq. 11) of the motion the
    /// projection and the wall contact left, and the velocity correction
    /// `u += Δt S(fⁿ⁺¹ − fⁿ)` (eq. 12) written into `u, v, w`; the particle's motion becomes
    /// `Uⁿ⁺¹`, and `Uⁿ` is kept in [`ParticleState::previous`] for the kinematics.
    pub fn correct(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &mut [ParticleState],
        u: &mut [f64],
        v: &mut [f64],
        w: &mut [f64],
    ) {
        for (work, s) in self.work.iter_mut().zip(states.iter_mut()) {
            let motion = work.next;
            for ((d, &r), &ut) in work.delta.iter_mut().zip(&work.offsets).zip(&work.u_tilde) {
                *d = sub(motion.at(r), ut);
            }
            for (f, d) in s.multiplier.iter_mut().zip(&work.delta) {
                *f = add(*f, scale(1.0 / dt, *d));
            }
            work.stencils.spread(grid, &work.delta, &work.dv, u, v, w);
            s.previous = s.motion;
            s.motion = motion;
        }
    }

    /// Step 8: positions and orientations to `tⁿ⁺¹` with the mean of `Uⁿ` and `Uⁿ⁺¹`.
    pub fn advance(&mut self, grid: &Grid, dt: f64, states: &mut [ParticleState]) {
        let (lx, lz) = (grid.nx as f64 * grid.h, grid.nz as f64 * grid.h);
        for s in states.iter_mut() {
            let u_mean = scale(0.5, add(s.previous.velocity, s.motion.velocity));
            let w_mean = scale(0.5, add(s.previous.omega, s.motion.omega));
            let mut x = add(s.position, scale(dt, u_mean));
            x[0] = x[0].rem_euclid(lx);
            x[2] = x[2].rem_euclid(lz);
            s.position = x;
            s.orientation = s.orientation.rotated_space(w_mean, dt);
            s.orientation.renormalize();
        }
    }

    /// The particles' shapes, in scene order.
    pub fn shapes(&self) -> Vec<Spheroid> {
        self.work.iter().map(|w| w.shape).collect()
    }

    /// The samples of every particle.
    pub fn samples(states: &[ParticleState]) -> Vec<ParticleSample> {
        states
            .iter()
            .map(|s| ParticleSample {
                position: s.position,
                axis: s.orientation.axis(),
                velocity: s.motion.velocity,
                omega: s.motion.omega,
            })
            .collect()
    }
}
