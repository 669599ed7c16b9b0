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
//! The particle stages run in parallel and give the same bits on any number of threads as
//! the serial walk over the particles in scene order did (`tests` keeps that walk as the
//! reference): what is per particle (node positions, stencils, interpolation of the read-only
//! fields, the rigid-body projection, the new multiplier) runs in parallel over the particles;
//! spreading, where the stencils of neighbouring particles overlap, runs in parallel over
//! blocks of y-planes, one per thread ([`spread_all`]): each block adds the contributions that
//! fall in its planes particle by particle in scene order, and within a particle in node and
//! stencil-point order ([`super::Stencils::spread_block`]), so every field value receives the
//! same products in the same order, starting from the same value, as in the serial walk. The
//! contact stage's clusters and pairs run in parallel too ([`super::contact`]).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::contact::Cluster;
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
    /// The lowest and highest y-plane each component's stencils add to, for spreading block
    /// by block.
    spans: [Option<(usize, usize)>; 3],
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
    /// roots, whether each particle is in a pair, each root's cluster) and each cluster's
    /// members, links and sub-stepping vectors, kept from step to step.
    pub(super) history: Vec<PairState>,
    pub(super) root: Vec<usize>,
    pub(super) linked: Vec<bool>,
    pub(super) slot: Vec<usize>,
    pub(super) clusters: Vec<Cluster>,
    /// Pair gaps that fell back to the support planes.
    pub(super) fallbacks: u64,
    /// Per component, the x-rows the last [`Particles::spread_multiplier`] wrote to.
    touched: [Vec<bool>; 3],
    /// Run the serial reference of the particle stages instead (`tests`).
    #[cfg(test)]
    pub(crate) serial: bool,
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
                spans: [None; 3],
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
                slot: Vec::with_capacity(specs.len()),
                clusters: Vec::new(),
                fallbacks: 0,
                touched: Default::default(),
                #[cfg(test)]
                serial: false,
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

    /// Step 2: recomputes the stencils at the current node positions (in parallel over the
    /// particles) and spreads the multipliers into `(fu, fv, fw)` (which the caller zeroed;
    /// in parallel over y-planes, [`spread_all`]).
    pub fn spread_multiplier(
        &mut self,
        grid: &Grid,
        states: &[ParticleState],
        fu: &mut [f64],
        fv: &mut [f64],
        fw: &mut [f64],
    ) {
        #[cfg(test)]
        if self.serial {
            return self.spread_multiplier_serial(grid, states, fu, fv, fw);
        }
        self.work
            .par_iter_mut()
            .zip(states.par_iter())
            .for_each(|(w, s)| {
                w.nodes.offsets_space(&s.orientation, &mut w.offsets);
                w.positions.clear();
                w.positions
                    .extend(w.offsets.iter().map(|&r| add(s.position, r)));
                w.stencils.update(grid, &w.positions);
                w.spans = Component::ALL.map(|c| w.stencils.plane_span(grid, c));
            });
        for (comp, rows) in Component::ALL.into_iter().zip(&mut self.touched) {
            rows.clear();
            rows.resize(grid.rows_in(comp.field_len(grid)), false);
        }
        spread_all(
            grid,
            &self.work,
            |i| &states[i].multiplier,
            [fu, fv, fw],
            Some(&mut self.touched),
        );
    }

    /// The x-rows (`j · nz + k`, [`Grid::row_of`] the index) that the last [`Self::spread_multiplier`]
    /// wrote to, per component `u, v, w`, sorted and without repeats, into `rows`: everywhere
    /// else the spread forcing is exactly zero, so the step clears and adds it on these rows
    /// only instead of on the whole fields.
    pub fn spread_rows(&self, rows: &mut [Vec<usize>; 3]) {
        for (out, touched) in rows.iter_mut().zip(&self.touched) {
            out.clear();
            out.extend(
                touched
                    .iter()
                    .enumerate()
                    .filter_map(|(r, &t)| t.then_some(r)),
            );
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
    /// the correction; in parallel over the particles.
    pub fn project_rigid(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &[ParticleState],
        u: &[f64],
        v: &[f64],
        w: &[f64],
    ) {
        #[cfg(test)]
        if self.serial {
            for ((work, s), spec) in self.work.iter_mut().zip(states).zip(&self.specs) {
                project_one(grid, dt, (work, s, spec), (u, v, w));
            }
            return;
        }
        self.work
            .par_iter_mut()
            .zip(states.par_iter())
            .zip(self.specs.par_iter())
            .for_each(|((work, s), spec)| project_one(grid, dt, (work, s, spec), (u, v, w)));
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
        #[cfg(test)]
        if self.serial {
            return self.correct_serial(grid, dt, states, u, v, w);
        }
        self.work
            .par_iter_mut()
            .zip(states.par_iter_mut())
            .for_each(|(work, s)| {
                correct_one(dt, work, s);
            });
        let work = &self.work;
        spread_all(grid, work, |i| &work[i].delta, [u, v, w], None);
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

/// The rigid-body projection of one particle (see [`Particles::project_rigid`]).
fn project_one(
    grid: &Grid,
    dt: f64,
    (work, s, spec): (&mut Work, &ParticleState, &ParticleSpec),
    (u, v, w): (&[f64], &[f64], &[f64]),
) {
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

/// The correction of one particle without its spreading (see [`Particles::correct`]): the
/// node increments `δ = U + ω×r − ũ` into `work.delta`, the new multiplier, the motion.
fn correct_one(dt: f64, work: &mut Work, s: &mut ParticleState) {
    let motion = work.next;
    for ((d, &r), &ut) in work.delta.iter_mut().zip(&work.offsets).zip(&work.u_tilde) {
        *d = sub(motion.at(r), ut);
    }
    for (f, d) in s.multiplier.iter_mut().zip(&work.delta) {
        *f = add(*f, scale(1.0 / dt, *d));
    }
    s.previous = s.motion;
    s.motion = motion;
}

/// Spreads `forces(i)` of every particle `i` into the three fields `u, v, w`, in parallel
/// over blocks of y-planes, one block per thread ([`spread_blocks`]): each block walks the
/// particles in scene order and adds what falls in its planes ([`Stencils::spread_block`]), so
/// each value receives the products of the serial spread (particle, node, stencil point) in
/// that order, whatever the thread count and the blocks. Marks the x-rows it writes to in
/// `rows`, if given (one flag per row of each component, cleared by the caller).
fn spread_all<'a>(
    grid: &Grid,
    work: &'a [Work],
    forces: impl Fn(usize) -> &'a [Vec3] + Sync,
    fields: [&mut [f64]; 3],
    rows: Option<&mut [Vec<bool>; 3]>,
) {
    for (comp, field) in Component::ALL.into_iter().zip(&fields) {
        assert_eq!(field.len(), comp.field_len(grid), "{comp:?} field length");
    }
    let rows = rows.map(|r| {
        let [u, v, w] = r;
        for (r, f) in [&*u, &*v, &*w].into_iter().zip(&fields) {
            assert_eq!(r.len(), grid.rows_in(f.len()), "one flag per x-row");
        }
        [u.as_mut_slice(), v.as_mut_slice(), w.as_mut_slice()]
    });
    let blocks = rayon::current_num_threads().clamp(1, grid.ny);
    spread_blocks(grid, (work, &forces), [0; 3], fields, rows, blocks);
}

/// Spreads into the planes `first[c]..` of each field that `out[c]` holds (and marks `rows`),
/// split into `blocks` blocks of whole planes, the halves in parallel (`rayon::join`: no
/// allocation); one block walks every particle whose planes it holds in scene order.
fn spread_blocks<'a, F: Fn(usize) -> &'a [Vec3] + Sync>(
    grid: &Grid,
    (work, forces): (&'a [Work], &F),
    first: [usize; 3],
    out: [&mut [f64]; 3],
    rows: Option<[&mut [bool]; 3]>,
    blocks: usize,
) {
    let plane = grid.stride();
    if blocks <= 1 {
        let (mut out, mut rows) = (out, rows);
        for (i, w) in work.iter().enumerate() {
            let inside = (0..3).any(|c| {
                let planes = first[c]..first[c] + out[c].len() / plane;
                w.spans[c].is_some_and(|(lo, hi)| lo < planes.end && hi >= planes.start)
            });
            if !inside {
                continue;
            }
            let [fu, fv, fw] = &mut out;
            let rows = rows
                .as_mut()
                .map(|[a, b, c]| [&mut **a, &mut **b, &mut **c]);
            w.stencils.spread_block(
                grid,
                (forces(i), &w.dv),
                first,
                [&mut **fu, &mut **fv, &mut **fw],
                rows,
            );
        }
        return;
    }
    // every field is split at the same plane: u's and w's ny planes, v's ny + 1 (the last
    // block holds the top wall plane)
    let half = blocks / 2;
    let mid = first[0] + out[0].len() / plane * half / blocks;
    let cut = |c: usize| (mid - first[c]) * plane;
    let [u, v, w] = out;
    let ((u0, u1), (v0, v1), (w0, w1)) = (
        u.split_at_mut(cut(0)),
        v.split_at_mut(cut(1)),
        w.split_at_mut(cut(2)),
    );
    let (rows0, rows1) = match rows {
        Some([ru, rv, rw]) => {
            let at = |c: usize| grid.rows_in(cut(c));
            let ((ru0, ru1), (rv0, rv1), (rw0, rw1)) = (
                ru.split_at_mut(at(0)),
                rv.split_at_mut(at(1)),
                rw.split_at_mut(at(2)),
            );
            (Some([ru0, rv0, rw0]), Some([ru1, rv1, rw1]))
        }
        None => (None, None),
    };
    rayon::join(
        || spread_blocks(grid, (work, forces), first, [u0, v0, w0], rows0, half),
        || {
            spread_blocks(
                grid,
                (work, forces),
                [mid; 3],
                [u1, v1, w1],
                rows1,
                blocks - half,
            )
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Fluid, InitialFlow, Model, ModelConfig, Polymer, Scene};

    /// The particle stages as they were before they ran in parallel, kept as the reference:
    /// each walks the particles one after the other in scene order and spreads each
    /// particle's nodes into the whole fields ([`Stencils::spread`]).
    impl Particles {
        pub(super) fn spread_multiplier_serial(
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
            // the rows as the serial spread_rows named them: those of every stencil point
            for (comp, touched) in Component::ALL.into_iter().zip(&mut self.touched) {
                touched.clear();
                touched.resize(grid.rows_in(comp.field_len(grid)), false);
                for w in &self.work {
                    for l in 0..w.stencils.len() {
                        for &i in w.stencils.get(l, comp).idx {
                            touched[grid.row_of(i)] = true;
                        }
                    }
                }
            }
        }

        pub(super) fn correct_serial(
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
    }

    const N: usize = 20;

    /// 24 spheroids (a = 0.2, b = 0.055 = 1.1 h) on 20³ cells in three rings along z (periodic),
    /// each of eight with surface gaps of 0.015 < h, so that the stencils of neighbours overlap
    /// (and the pairs are in contact); the lowest ring 0.02 from the wall (the mirror fold);
    /// free, fixed-center and one fixed, one heavier than the fluid. The rings are beyond each
    /// other's pair search (centres 0.52 apart or more, the spheres' search reaches 0.5 and
    /// the step's travel), and in a ring only neighbours are candidates (the next but one are
    /// 0.25 apart, the capsules' search reaches 0.21 and the travel): three contact clusters
    /// of eight pairs, i.e. two tasks of the contact stage each.
    fn crowd(kernel: Kernel) -> Scene {
        let particles = (0..24)
            .map(|i| {
                let (r, k) = ((i / 8) as f64, (i % 8) as f64);
                let axis = [1.0, 0.1 * r, 0.0];
                let norm = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
                ParticleSpec {
                    a: 0.2,
                    b: 0.055,
                    position: [0.1 + 0.35 * r, [-0.425, 0.0, 0.38][i / 8], 0.05 + 0.125 * k],
                    axis: axis.map(|x| x / norm),
                    motion: match i {
                        4 => Motion::Fixed,
                        _ if i % 3 == 1 => Motion::FixedCenter,
                        _ => Motion::Free,
                    },
                    density_ratio: if i == 2 { 1.5 } else { 1.0 },
                }
            })
            .collect();
        Scene {
            particles,
            spacing: 1.0,
            contact: WallContact::default(),
            kernel,
        }
    }

    fn config() -> ModelConfig {
        ModelConfig {
            grid: Grid::new(N, N, N, 1.0 / N as f64),
            fluid: Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(Polymer {
                    de: 1.0,
                    alpha: 0.2,
                }),
            },
            initial: InitialFlow::Couette,
            dt: 2e-3,
            conformation: Default::default(),
            formulation: Default::default(),
        }
    }

    /// Field values of `u` that the stencils of two particles or more share.
    fn shared_values(m: &mut Model) -> usize {
        let p = m.particles_mut().unwrap();
        let mut owner = vec![usize::MAX; N * N * N];
        let mut shared = vec![false; N * N * N];
        for (i, w) in p.work.iter().enumerate() {
            for l in 0..w.stencils.len() {
                for &k in w.stencils.get(l, Component::U).idx {
                    if owner[k] != usize::MAX && owner[k] != i {
                        shared[k] = true;
                    }
                    owner[k] = i;
                }
            }
        }
        shared.iter().filter(|&&s| s).count()
    }

    /// The contact clusters of the last step: the candidate pairs of each, by first particle.
    fn clusters(m: &Model) -> std::collections::BTreeMap<usize, usize> {
        fn find(root: &[usize], mut p: usize) -> usize {
            while root[p] != p {
                p = root[p];
            }
            p
        }
        let mut root: Vec<usize> = (0..24).collect();
        for pair in &m.state().pairs {
            let (a, b) = (find(&root, pair.key.i), find(&root, pair.key.j));
            root[a.max(b)] = a.min(b);
        }
        let mut links = std::collections::BTreeMap::new();
        for pair in &m.state().pairs {
            *links.entry(find(&root, pair.key.i)).or_insert(0) += 1;
        }
        links
    }

    /// What a run of the crowd gives: the state's bytes, the values two particles' stencils
    /// shared after the first step, the candidate pairs of each contact cluster then, and
    /// the pairs whose tangential spring is stretched at the end (the contact acted).
    struct Crowd {
        state: Vec<u8>,
        shared: usize,
        clusters: std::collections::BTreeMap<usize, usize>,
        springs: usize,
    }

    /// The crowd after `steps` steps, on `threads` threads, by the parallel stages or the
    /// serial reference.
    fn run(kernel: Kernel, threads: usize, serial: bool, steps: usize) -> Crowd {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut m = Model::with_scene(config(), &crowd(kernel)).unwrap();
            m.particles_mut().unwrap().serial = serial;
            m.step();
            let shared = shared_values(&mut m);
            let clusters = clusters(&m);
            for _ in 1..steps {
                m.step();
            }
            let springs = m
                .state()
                .pairs
                .iter()
                .filter(|p| p.spring != [0.0; 3])
                .count();
            let mut state = Vec::new();
            m.encode_state(&mut state).unwrap();
            Crowd {
                state,
                shared,
                clusters,
                springs,
            }
        })
    }

    /// Many particles with overlapping stencils, free, fixed-center and fixed, one heavier, in
    /// three clusters of pairs in contact: four steps of the parallel particle stages on 1, 2
    /// and 3 threads give the state of the serial reference bit for bit (velocity, pressure,
    /// conformation, every particle's centre, orientation, motion and node multipliers, every
    /// pair's history), for each transfer kernel. The reference spreads particle by particle
    /// into the whole fields, and runs the contact clusters one after the other, each pair of
    /// a sub-step added as it is evaluated.
    #[test]
    fn many_particles_give_the_serial_bits_on_any_thread_count() {
        for kernel in Kernel::ALL {
            let reference = run(kernel, 1, true, 4);
            assert!(reference.shared > 0, "{kernel}: no stencils overlap");
            println!(
                "{kernel}: {} values of u shared by two particles' stencils or more; clusters \
                 (first particle: pairs) {:?}; {} springs stretched",
                reference.shared, reference.clusters, reference.springs
            );
            assert_eq!(
                reference.clusters.len(),
                3,
                "{kernel}: clusters {:?}",
                reference.clusters
            );
            assert!(
                reference
                    .clusters
                    .values()
                    .all(|&n| n >= 2 * super::super::contact::LINKS_PER_TASK),
                "{kernel}: a cluster fits in one task: {:?}",
                reference.clusters
            );
            assert!(reference.springs > 0, "{kernel}: no contact acted");
            for threads in [1, 2, 3] {
                let parallel = run(kernel, threads, false, 4);
                assert!(
                    parallel.state == reference.state,
                    "{kernel}, {threads} thread(s): the state differs from the serial reference"
                );
            }
        }
    }

    /// Spreading block by block ([`Stencils::spread_block`] over blocks of y-planes that
    /// cover the fields: single planes, uneven blocks, the whole field) is the whole-field
    /// spread bit for bit, for each kernel, with nodes beside both walls (the mirror fold)
    /// and across the periodic seams, onto non-zero fields; and it marks exactly the rows of
    /// the stencil points. The nodes are in no plane order, so that a block that walked them
    /// out of order would add to a value in another order.
    #[test]
    fn spreading_block_by_block_is_the_whole_field_spread() {
        let grid = Grid::new(8, 10, 6, 0.1);
        let positions: Vec<Vec3> = (0..40)
            .map(|l| {
                let t = l as f64;
                [
                    (0.37 * t).rem_euclid(0.8) - 0.02,
                    -0.5 + (0.61 * t).rem_euclid(1.0),
                    (0.23 * t).rem_euclid(0.6) + 0.01,
                ]
            })
            .collect();
        let forces: Vec<Vec3> = (0..40)
            .map(|l| {
                let t = l as f64;
                [(1.3 * t).sin(), (0.7 * t).cos() - 0.2, 0.1 * t - 1.9]
            })
            .collect();
        let dv: Vec<f64> = (0..40).map(|l| 1e-3 * (1.0 + 0.1 * l as f64)).collect();
        let plane = grid.plane();
        // the first plane of each block (the last block holds v's top wall plane too)
        let splits: [&[usize]; 4] = [
            &[0],
            &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9],
            &[0, 3, 4, 9],
            &[0, 7],
        ];
        for kernel in Kernel::ALL {
            let stencils = Stencils::with_kernel(&grid, kernel, &positions);
            let start = |len: usize| (0..len).map(|i| 0.01 * i as f64 - 1.0).collect::<Vec<_>>();
            let mut whole = [
                start(grid.cells()),
                start(grid.v_len()),
                start(grid.cells()),
            ];
            {
                let [u, v, w] = &mut whole;
                stencils.spread(&grid, &forces, &dv, u, v, w);
            }
            let mut expected: Vec<Vec<bool>> = Component::ALL
                .iter()
                .map(|c| vec![false; c.field_len(&grid) / grid.nx])
                .collect();
            for (comp, rows) in Component::ALL.into_iter().zip(&mut expected) {
                for l in 0..stencils.len() {
                    for &i in stencils.get(l, comp).idx {
                        rows[i / grid.nx] = true;
                    }
                }
                let span = stencils.plane_span(&grid, comp).unwrap();
                let planes: Vec<usize> = (0..rows.len() / grid.nz)
                    .filter(|j| rows[j * grid.nz..(j + 1) * grid.nz].iter().any(|&r| r))
                    .collect();
                assert_eq!(
                    (planes[0], *planes.last().unwrap()),
                    span,
                    "{kernel}, {comp:?}: planes"
                );
            }
            for split in splits {
                let mut blocks = [
                    start(grid.cells()),
                    start(grid.v_len()),
                    start(grid.cells()),
                ];
                let mut rows: Vec<Vec<bool>> =
                    expected.iter().map(|r| vec![false; r.len()]).collect();
                for (b, &j0) in split.iter().enumerate() {
                    let end = |c: usize| match split.get(b + 1) {
                        Some(&j1) => j1,
                        None => Component::ALL[c].field_len(&grid) / plane,
                    };
                    let [u, v, w] = &mut blocks;
                    let [ru, rv, rw] = &mut rows[..] else {
                        unreachable!()
                    };
                    stencils.spread_block(
                        &grid,
                        (&forces, &dv),
                        [j0; 3],
                        [
                            &mut u[j0 * plane..end(0) * plane],
                            &mut v[j0 * plane..end(1) * plane],
                            &mut w[j0 * plane..end(2) * plane],
                        ],
                        Some([
                            &mut ru[j0 * grid.nz..end(0) * grid.nz],
                            &mut rv[j0 * grid.nz..end(1) * grid.nz],
                            &mut rw[j0 * grid.nz..end(2) * grid.nz],
                        ]),
                    );
                }
                assert_eq!(rows, expected, "{kernel}, blocks at {split:?}: rows");
                for (c, (a, b)) in whole.iter().zip(&blocks).enumerate() {
                    assert!(
                        a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{kernel}, blocks at {split:?}, component {c}: differs"
                    );
                }
            }
        }
    }
}
