//! The contact stage ([`crate::Stage::Contact`]): the paper's DEM contact of the free
//! particles with the moving walls and with each other (solver.md §5.3–5.4, the paper's §2.2),
//! its law ([`WallContact`]) and the sub-stepped impulse it adds to the rigid-body motion of
//! the step.
//!
//! The stage runs between the rigid-body projection (and the pair search,
//! [`super::pairs`]) and the correction: it takes the hydrodynamic motion `Uⁿ⁺¹`, `ωⁿ⁺¹` of
//! the projection and adds the impulse `Δt F_c`, `Δt T_c` of the contacts over the step, so
//! that the new multiplier and the velocity correction see the motion with the collision.
//!
//! A free particle that is in no candidate pair meets only the walls ([`wall_impulse`], the
//! single-particle contact). The particles linked by candidate pairs form clusters; each
//! cluster is sub-stepped as one ([`cluster_impulse`]): at each sub-step every wall and pair
//! force is evaluated at the sub-stepped centres and orientations, the pair forces act on both
//! particles equal and opposite at the contact point (torques about each centre), and then
//! every member's motion is updated. A held particle (`fixed`, `fixed-center`) in a pair is an
//! obstacle that moves as the projection left it and takes no impulse, as a wall.
//!
//! In parallel, bit for bit the serial walk (`tests` keeps that walk as the reference): the
//! clusters and the lone particles' wall contacts are independent (each touches only its own
//! particles and pairs), so they run in parallel and are written back in the order of their
//! first particle; within a cluster's sub-step every pair's gap and force is evaluated in
//! parallel (each writes only its own history) and the forces are added to the members in key
//! order, after the walls', as the serial walk added them. The result does not depend on the
//! thread count.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::linalg::{add, cross, dot, norm, scale, solve_spd, sub};
use super::pairs::{PairKey, PairState, Reach, image_offset, pair_gap, placed};
use super::{
    Impulse, Motion, ParticleState, Particles, Quaternion, RigidBody, RigidMotion, Spheroid, Vec3,
};
use crate::grid::Grid;
use crate::params::WALL_SPEED;

/// The paper's DEM wall contact (eqs. 16–20 with the ellipsoid adaptation of solver.md §5.3):
/// Hertz normal force `k_n δ^{3/2} − η_n v_n` with `δ = d_c − d` (activated below the gap
/// `d_c = h`, the gap-based choice of pitfall 1), damping `η_n = 2√(M k_n)`; a Mindlin
/// tangential spring `k_t = 8 G* √R* δ^{1/2}` with damping `η_t = 2√(M k_t)` on the slip of
/// the contact point against the moving wall, capped by Coulomb `|F_t| ≤ μ F_n`; radius
/// `r_c = (a + 2b)/3`, `E = 3·10⁴`, `σ = 0.33`, `μ = 0.2`.
///
/// Between two particles the same law with the pair's constants ([`WallContact::pair_stiffness`],
/// [`WallContact::pair_shear_coefficient`]: `R* = r_c,i r_c,j/(r_c,i + r_c,j)`, both of the
/// same material), `M = 2 M_i M_j/(M_i + M_j)` in the dampers (the particle's mass `M` for a
/// pair of equal particles, as the paper's `2√(M k_n)`; `M` of the free one against a held
/// particle), the normal along the connector of the Lin–Han witness points from `i` to `j`,
/// the slip of `j` against `i` at their midpoint, and Coulomb `μ = 0.3`
/// ([`WallContact::pair_friction`]).
///
/// Sub-stepping: at least [`WallContact::substeps`] (the paper's 10) DEM sub-steps per fluid
/// step, and more when the fluid step is longer, so that a sub-step never exceeds
/// [`WallContact::substep_max`] (half the explicit stability limit of the dampers). The contact
/// therefore puts no limit on the fluid step.
///
/// Two choices the paper leaves open (recorded here and in the provenance): the normal force is
/// clamped at zero (the damper cannot pull a separating particle back to the wall), and the
/// tangential spring is the contact's history: it lives in [`ParticleState::wall_springs`],
/// is carried from step to step (and in a checkpoint) and is reset when the gap opens beyond
/// `d_c`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WallContact {
    /// Young's modulus (dimensionless, units of ρ_f U_c²).
    pub young: f64,
    /// Poisson ratio.
    pub poisson: f64,
    /// Activation gap `d_c` in units of h.
    pub activation_cells: f64,
    /// Fewest DEM sub-steps per fluid step.
    pub substeps: u32,
    /// Coulomb friction coefficient particle–wall.
    #[serde(default = "default_wall_friction")]
    pub friction: f64,
    /// Coulomb friction coefficient particle–particle.
    #[serde(default = "default_pair_friction")]
    pub pair_friction: f64,
}

fn default_wall_friction() -> f64 {
    0.2
}

fn default_pair_friction() -> f64 {
    0.3
}

impl Default for WallContact {
    fn default() -> Self {
        Self {
            young: 3e4,
            poisson: 0.33,
            activation_cells: 1.0,
            substeps: 10,
            friction: default_wall_friction(),
            pair_friction: default_pair_friction(),
        }
    }
}

/// Radius of the contact curvature of the ellipsoid adaptation, `r_c = (a + 2b)/3`.
fn contact_radius(shape: &Spheroid) -> f64 {
    (shape.a + 2.0 * shape.b) / 3.0
}

impl WallContact {
    /// Hertz stiffness `k_n = (4/3) E* √R*` against a plane (R* = r_c, wall of the same
    /// material, `E* = [2(1 − σ²)/E]⁻¹`).
    pub fn stiffness(&self, shape: &Spheroid) -> f64 {
        let e_star = 1.0 / (2.0 * (1.0 - self.poisson * self.poisson) / self.young);
        4.0 / 3.0 * e_star * contact_radius(shape).sqrt()
    }

    /// Mindlin coefficient `8 G* √R*` of the tangential stiffness `k_t = 8 G* √R* δ^{1/2}`,
    /// with `G* = [2(2 − σ)/G]⁻¹`, `G = E/(2(1 + σ))`.
    pub fn shear_coefficient(&self, shape: &Spheroid) -> f64 {
        let g = self.young / (2.0 * (1.0 + self.poisson));
        let g_star = 1.0 / (2.0 * (2.0 - self.poisson) / g);
        8.0 * g_star * contact_radius(shape).sqrt()
    }

    /// The paper's damping `η_n = 2√(M k_n)` with `M = ρ_r V`.
    pub fn damping(&self, shape: &Spheroid, rho: f64) -> f64 {
        2.0 * (rho * shape.volume() * self.stiffness(shape)).sqrt()
    }

    /// A lower bound of the mass the contact point carries, `1/(1/M + l²/J_⊥)` with lever
    /// `l ≤ a` and `J_⊥ = M(a² + b²)/5`: `M/(1 + 5a²/(a² + b²))` (2M/7 for a sphere), with
    /// `M = ρ_r V`.
    pub fn effective_mass(shape: &Spheroid, rho: f64) -> f64 {
        let (a2, b2) = (shape.a * shape.a, shape.b * shape.b);
        rho * shape.volume() / (1.0 + 5.0 * a2 / (a2 + b2))
    }

    /// Longest DEM sub-step: half the explicit-Euler limit `2 m_eff/η` of the stiffer damper
    /// (`η_n`, or `η_t` at the deepest activation `δ = d_c`; the Hertz springs are far softer
    /// at these gaps and do not bind).
    pub fn substep_max(&self, shape: &Spheroid, rho: f64, h: f64) -> f64 {
        let m = rho * shape.volume();
        let eta_t =
            2.0 * (m * self.shear_coefficient(shape) * (self.activation_cells * h).sqrt()).sqrt();
        Self::effective_mass(shape, rho) / self.damping(shape, rho).max(eta_t)
    }

    /// DEM sub-steps over a fluid step `dt`: at least [`WallContact::substeps`], and enough
    /// that none exceeds [`WallContact::substep_max`].
    pub fn substeps_for(&self, shape: &Spheroid, rho: f64, dt: f64, h: f64) -> u32 {
        let need = (dt / self.substep_max(shape, rho, h)).ceil();
        // a fluid step is far below 2³² sub-steps; saturate rather than wrap
        self.substeps
            .max(1)
            .max(need.min(f64::from(u32::MAX)) as u32)
    }

    /// `E* = [2(1 − σ²)/E]⁻¹` (two bodies of this material).
    fn e_star(&self) -> f64 {
        1.0 / (2.0 * (1.0 - self.poisson * self.poisson) / self.young)
    }

    /// `G* = [2(2 − σ)/G]⁻¹`, `G = E/(2(1 + σ))`.
    fn g_star(&self) -> f64 {
        let g = self.young / (2.0 * (1.0 + self.poisson));
        1.0 / (2.0 * (2.0 - self.poisson) / g)
    }

    /// Hertz stiffness of a pair, `k_n = (4/3) E* √R*` with `R* = r_i r_j/(r_i + r_j)`.
    pub fn pair_stiffness(&self, first: &Spheroid, second: &Spheroid) -> f64 {
        4.0 / 3.0 * self.e_star() * pair_radius(first, second).sqrt()
    }

    /// Mindlin coefficient `8 G* √R*` of a pair (`k_t = 8 G* √R* δ^{1/2}`).
    pub fn pair_shear_coefficient(&self, first: &Spheroid, second: &Spheroid) -> f64 {
        8.0 * self.g_star() * pair_radius(first, second).sqrt()
    }

    /// The law of a pair; `masses` are `ρ_r V` of each, `None` for a held particle (at most
    /// one of the two).
    fn pair_law(
        &self,
        (first, second): (&Spheroid, &Spheroid),
        masses: (Option<f64>, Option<f64>),
        h: f64,
    ) -> ContactLaw {
        let mass = match masses {
            (Some(m1), Some(m2)) => 2.0 * m1 * m2 / (m1 + m2),
            (Some(m), None) | (None, Some(m)) => m,
            (None, None) => f64::NAN,
        };
        ContactLaw {
            k_n: self.pair_stiffness(first, second),
            c_t: self.pair_shear_coefficient(first, second),
            mass,
            mu: self.pair_friction,
            d_c: self.activation_cells * h,
        }
    }

    fn law(&self, shape: &Spheroid, rho: f64, h: f64) -> ContactLaw {
        ContactLaw {
            k_n: self.stiffness(shape),
            c_t: self.shear_coefficient(shape),
            mass: rho * shape.volume(),
            mu: self.friction,
            d_c: self.activation_cells * h,
        }
    }
}

/// `R* = r_i r_j/(r_i + r_j)` of two contact radii.
fn pair_radius(first: &Spheroid, second: &Spheroid) -> f64 {
    let (r1, r2) = (contact_radius(first), contact_radius(second));
    r1 * r2 / (r1 + r2)
}

/// The contact law of one particle against a plane (or of a pair), with its constants
/// evaluated.
#[derive(Debug, Clone, Copy)]
struct ContactLaw {
    k_n: f64,
    c_t: f64,
    mass: f64,
    mu: f64,
    d_c: f64,
}

impl ContactLaw {
    /// The fastest damping rate of this contact, `max(η_n, η_t(δ = d_c))/m` for the mass `m`
    /// that the contact point carries: a sub-step of at most half the explicit-Euler limit
    /// `2/rate` of every damper a particle meets keeps the sub-stepping stable.
    fn damping_rate(&self, carried: f64) -> f64 {
        let eta_n = 2.0 * (self.mass * self.k_n).sqrt();
        let eta_t = 2.0 * (self.mass * self.c_t * self.d_c.sqrt()).sqrt();
        eta_n.max(eta_t) / carried
    }

    /// Force on the particle at gap `gap` from a plane with unit normal `n` (into the fluid)
    /// for the contact-point velocity `v_rel` relative to the wall, over a sub-step `ds`;
    /// updates the tangential spring `spring` (reset when the contact is open).
    fn force(&self, gap: f64, n: Vec3, v_rel: Vec3, spring: &mut Vec3, ds: f64) -> Vec3 {
        if gap >= self.d_c {
            *spring = [0.0; 3];
            return [0.0; 3];
        }
        let delta = self.d_c - gap;
        let v_n = dot(v_rel, n);
        let eta_n = 2.0 * (self.mass * self.k_n).sqrt();
        let f_n = (self.k_n * delta.powf(1.5) - eta_n * v_n).max(0.0);
        // slip of the contact point; the spring stays in the tangent plane
        let slip = sub(v_rel, scale(v_n, n));
        let stretched = add(sub(*spring, scale(dot(*spring, n), n)), scale(ds, slip));
        let k_t = self.c_t * delta.sqrt();
        let eta_t = 2.0 * (self.mass * k_t).sqrt();
        let f_t = sub(scale(-k_t, stretched), scale(eta_t, slip));
        let (cap, size) = (self.mu * f_n, dot(f_t, f_t).sqrt());
        let f_t = if size > cap {
            // sliding: Coulomb's force, and the spring that (with the damper) gives it
            let f_t = scale(cap / size, f_t);
            *spring = scale(-1.0 / k_t, add(f_t, scale(eta_t, slip)));
            f_t
        } else {
            *spring = stretched;
            f_t
        };
        add(scale(f_n, n), f_t)
    }
}

impl Particles {
    /// The pair-search stage: the candidate pairs of the step (module [`super::pairs`]), from
    /// the centres at `tⁿ` and the motions of the rigid-body projection and of the last step.
    pub fn pair_search(&mut self, grid: &Grid, dt: f64, states: &[ParticleState]) {
        self.reach.clear();
        for ((work, s), spec) in self.work.iter().zip(states).zip(&self.specs) {
            let a = work.shape.a;
            let speed = |m: &RigidMotion| norm(m.velocity) + a * norm(m.omega);
            self.reach.push(Reach {
                centre: s.position,
                a,
                b: work.shape.b,
                axis: s.orientation.axis(),
                travel: dt * speed(&work.next).max(speed(&s.motion)),
                held: spec.motion != Motion::Free,
            });
        }
        let size = [grid.nx as f64 * grid.h, grid.ly(), grid.nz as f64 * grid.h];
        let d_c = self.contact.activation_cells * grid.h;
        self.search.search(&self.reach, size, d_c);
    }

    /// The candidate pairs of the last pair search, in key order.
    pub fn candidate_pairs(&self) -> &[PairKey] {
        &self.search.candidates
    }

    /// Pair gaps that fell back to the support planes (an overlap, or closest points that did
    /// not converge) since the particles were built.
    pub fn contact_fallbacks(&self) -> u64 {
        self.fallbacks
    }

    /// The start of the contact stage, shared by the parallel and the serial (reference) walk:
    /// this step's pair histories (the stored one of each candidate, or a fresh one) replace
    /// `pairs`, and the candidates link the particles into clusters (union by the smaller
    /// root: `root[p]` is its cluster's first particle, `linked[p]` whether it has a
    /// candidate). Returns the particle count.
    fn link_candidates(&mut self, pairs: &mut Vec<PairState>) -> usize {
        self.history.clear();
        for key in &self.search.candidates {
            let old = pairs.binary_search_by(|p| p.key.cmp(key)).ok();
            self.history
                .push(old.map_or_else(|| PairState::new(*key), |at| pairs[at]));
        }
        std::mem::swap(pairs, &mut self.history);
        let count = self.work.len();
        self.root.clear();
        self.root.extend(0..count);
        for key in &self.search.candidates {
            let (a, b) = (find(&mut self.root, key.i), find(&mut self.root, key.j));
            let (lo, hi) = (a.min(b), a.max(b));
            self.root[hi] = lo;
        }
        self.linked.clear();
        self.linked.resize(count, false);
        for key in &self.search.candidates {
            self.linked[key.i] = true;
            self.linked[key.j] = true;
        }
        for p in 0..count {
            let r = find(&mut self.root, p);
            self.root[p] = r;
        }
        count
    }

    /// The contact stage: for each free particle, the impulse of its contacts with the walls
    /// and with the other particles over the step (sub-stepped from the centres and
    /// orientations at `tⁿ`, the motion of the rigid-body projection frozen as the
    /// hydrodynamic part) is added to that motion with the particle's own inertia `ρ_r V`,
    /// `ρ_r J`. The wall springs in `states` and the pair histories in `pairs` (sorted by
    /// key; replaced by those of this step's candidates) carry the history. Held particles are
    /// left as the projection left them.
    pub fn contact(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &mut [ParticleState],
        pairs: &mut Vec<PairState>,
    ) {
        #[cfg(test)]
        if self.serial {
            return self.contact_serial(grid, dt, states, pairs);
        }
        let ly = grid.ly();
        let (lx, lz) = (grid.nx as f64 * grid.h, grid.nz as f64 * grid.h);
        let count = self.link_candidates(pairs);
        // the clusters, in the order of their first particle (the root: union by the smaller
        // root), their members in scene order, their links in key order
        let clusters = &mut self.clusters;
        self.slot.clear();
        self.slot.resize(count, usize::MAX);
        let mut used = 0;
        for p in 0..count {
            if self.linked[p] && self.root[p] == p {
                if clusters.len() == used {
                    clusters.push(Cluster::default());
                }
                clusters[used].clear();
                self.slot[p] = used;
                used += 1;
            }
        }
        for p in 0..count {
            if !self.linked[p] {
                continue;
            }
            let (work, spec, s) = (&self.work[p], &self.specs[p], &states[p]);
            let rho = spec.density_ratio;
            let body = match (spec.motion, work.body) {
                (Motion::Free, Some(body)) => Some(inertial(&body, rho)),
                _ => None,
            };
            clusters[self.slot[self.root[p]]].members.push(Member {
                index: p,
                shape: work.shape,
                rho,
                body,
                position: s.position,
                orientation: s.orientation,
                motion: work.next,
                wall_springs: s.wall_springs,
                impulse: Impulse::default(),
            });
        }
        for (at, key) in self.search.candidates.iter().enumerate() {
            let cluster = &mut clusters[self.slot[self.root[key.i]]];
            let slot = |p: usize| {
                cluster
                    .members
                    .binary_search_by(|m| m.index.cmp(&p))
                    .expect("both particles of a pair are in its cluster")
            };
            let link = Link {
                members: [slot(key.i), slot(key.j)],
                offset: image_offset(key, states[key.i].position, states[key.j].position, lx, lz),
            };
            cluster.links.push(link);
            cluster.histories.push(pairs[at]);
            cluster.at.push(at);
        }
        // Every cluster and every lone free particle touches only its own particles and pairs:
        // they run in parallel, each as the serial walk ran it, and are written back in order.
        let contact = &self.contact;
        let h = grid.h;
        rayon::join(
            || {
                clusters[..used].par_iter_mut().for_each(|c| {
                    c.fallbacks = 0;
                    cluster_impulse(
                        contact,
                        &mut c.members,
                        &c.links,
                        &mut c.histories,
                        (dt, h, ly),
                        (&mut c.scratch, &mut c.fallbacks),
                    );
                })
            },
            || {
                self.work
                    .par_iter_mut()
                    .zip(states.par_iter_mut())
                    .zip(self.specs.par_iter())
                    .zip(self.linked.par_iter())
                    .for_each(|(((work, s), spec), &linked)| {
                        if linked || spec.motion != Motion::Free {
                            return;
                        }
                        let Some(body) = work.body else {
                            debug_assert!(false, "the rigid-body projection runs first");
                            return;
                        };
                        let rho = spec.density_ratio;
                        let inertial = inertial(&body, rho);
                        let impulse = wall_impulse(
                            contact,
                            &work.shape,
                            (&inertial, rho),
                            (s.position, s.orientation),
                            &mut s.wall_springs,
                            work.next,
                            dt,
                            h,
                            ly,
                        );
                        work.next = add_impulse(&inertial, work.next, impulse);
                    })
            },
        );
        for c in &clusters[..used] {
            for m in &c.members {
                states[m.index].wall_springs = m.wall_springs;
                if let Some(body) = &m.body {
                    let work = &mut self.work[m.index];
                    work.next = add_impulse(body, work.next, m.impulse);
                }
            }
            for (history, &at) in c.histories.iter().zip(&c.at) {
                pairs[at] = *history;
            }
            self.fallbacks += c.fallbacks;
        }
    }
}

/// The root of `p` in the union–find forest `root`.
fn find(root: &mut [usize], mut p: usize) -> usize {
    while root[p] != p {
        root[p] = root[root[p]];
        p = root[p];
    }
    p
}

/// The inertia `ρ_r V`, `ρ_r J` that takes a contact impulse.
fn inertial(body: &RigidBody, rho: f64) -> RigidBody {
    RigidBody {
        volume: rho * body.volume,
        inertia: body.inertia.map(|row| row.map(|x| rho * x)),
    }
}

/// One particle of a cluster, sub-stepped by [`cluster_impulse`].
#[derive(Debug, Clone, Copy)]
pub(super) struct Member {
    /// Scene index.
    pub(super) index: usize,
    pub(super) shape: Spheroid,
    pub(super) rho: f64,
    /// `ρ_r V`, `ρ_r J` of a free particle; `None` for a held one (it takes no impulse).
    pub(super) body: Option<RigidBody>,
    /// Sub-stepped centre, orientation and motion (from `tⁿ` and the projection's motion).
    pub(super) position: Vec3,
    pub(super) orientation: Quaternion,
    pub(super) motion: RigidMotion,
    /// Bottom and top wall springs.
    pub(super) wall_springs: [Vec3; 2],
    /// The contact impulse summed over the sub-steps.
    pub(super) impulse: Impulse,
}

/// One candidate pair of a cluster: its members (slots, in key order `i`, `j`) and the shift
/// of `j`'s centre to the image that meets `i`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Link {
    pub(super) members: [usize; 2],
    pub(super) offset: Vec3,
}

/// One cluster of the contact stage, kept from step to step so that its vectors are reused:
/// its members, its links with their histories (in link order) and where each history lives in
/// the step's pair states, the sub-stepping's scratch and the fallbacks it counted.
#[derive(Debug, Clone, Default)]
pub(super) struct Cluster {
    members: Vec<Member>,
    links: Vec<Link>,
    histories: Vec<PairState>,
    at: Vec<usize>,
    scratch: ClusterScratch,
    fallbacks: u64,
}

impl Cluster {
    fn clear(&mut self) {
        self.members.clear();
        self.links.clear();
        self.histories.clear();
        self.at.clear();
    }
}

/// The vectors of [`cluster_impulse`]: the laws, the damping rate of each member, the force
/// and torque on each, and each link's contribution of the sub-step.
#[derive(Debug, Clone, Default)]
pub(super) struct ClusterScratch {
    wall_laws: Vec<ContactLaw>,
    pair_laws: Vec<ContactLaw>,
    rate: Vec<f64>,
    force: Vec<Vec3>,
    torque: Vec<Vec3>,
    pushes: Vec<Push>,
}

/// What one link adds in a sub-step: the force and torque on `i` and on `j` (zero where the
/// pair is apart) and whether its gap fell back to the support planes.
#[derive(Debug, Clone, Copy, Default)]
struct Push {
    touching: bool,
    fallback: bool,
    force: [Vec3; 2],
    torque: [Vec3; 2],
}

/// Links evaluated one task each below this many (rayon's split costs more than a few gaps).
pub(super) const LINKS_PER_TASK: usize = 4;

/// The contact impulses of a cluster over one fluid step `dt` (solver.md §5.4): `n` sub-steps,
/// at least [`WallContact::substeps`] and enough that each is at most half the explicit limit
/// of the dampers a particle meets (the rates of its walls within reach and of its pairs
/// summed); at each, every wall force of the free members and every pair force at the
/// sub-stepped positions, then every free member's motion, centre and orientation (held ones
/// turn with their own ω). `histories` are the links' pair states, in link order. The pair
/// forces of a sub-step are evaluated in parallel over the links (each writes only its own
/// history) and added to the members in link order, so the result is that of the serial walk,
/// bit for bit, on any number of threads. Returns `n`; `fallbacks` counts the gaps that fell
/// back to the support planes.
pub(super) fn cluster_impulse(
    contact: &WallContact,
    members: &mut [Member],
    links: &[Link],
    histories: &mut [PairState],
    (dt, h, ly): (f64, f64, f64),
    (scratch, fallbacks): (&mut ClusterScratch, &mut u64),
) -> u32 {
    assert_eq!(histories.len(), links.len(), "one history per link");
    let mass = |m: &Member| m.body.map(|_| m.rho * m.shape.volume());
    let carried = |m: &Member| WallContact::effective_mass(&m.shape, m.rho);
    let walls = [
        ([0.0, 1.0, 0.0], -0.5 * ly, [-WALL_SPEED, 0.0, 0.0]),
        ([0.0, -1.0, 0.0], 0.5 * ly, [WALL_SPEED, 0.0, 0.0]),
    ];
    let ClusterScratch {
        wall_laws,
        pair_laws,
        rate,
        force,
        torque,
        pushes,
    } = scratch;
    wall_laws.clear();
    wall_laws.extend(members.iter().map(|m| contact.law(&m.shape, m.rho, h)));
    pair_laws.clear();
    pair_laws.extend(links.iter().map(|l| {
        let [a, b] = l.members.map(|k| &members[k]);
        contact.pair_law((&a.shape, &b.shape), (mass(a), mass(b)), h)
    }));
    // the damping rate each free member sees: its walls within reach, its pairs
    rate.clear();
    rate.resize(members.len(), 0.0);
    for ((m, r), law) in members.iter().zip(rate.iter_mut()).zip(wall_laws.iter()) {
        if m.body.is_none() {
            continue;
        }
        let gaps = m.shape.wall_gaps(m.position[1], m.orientation.axis(), ly);
        let travel = dt * (norm(m.motion.velocity) + m.shape.a * norm(m.motion.omega));
        for gap in [gaps.bottom, gaps.top] {
            if gap < 2.0 * law.d_c + travel {
                *r += law.damping_rate(carried(m));
            }
        }
    }
    for (l, law) in links.iter().zip(pair_laws.iter()) {
        let [a, b] = l.members.map(|k| &members[k]);
        let carried = match (a.body, b.body) {
            (Some(_), Some(_)) => {
                let (ca, cb) = (carried(a), carried(b));
                ca * cb / (ca + cb)
            }
            (Some(_), None) => carried(a),
            _ => carried(b),
        };
        let r = law.damping_rate(carried);
        for k in l.members {
            if members[k].body.is_some() {
                rate[k] += r;
            }
        }
    }
    let fastest = rate.iter().copied().fold(0.0, f64::max);
    // a fluid step is far below 2³² sub-steps; saturate rather than wrap
    let n_sub = contact
        .substeps
        .max(1)
        .max((dt * fastest).ceil().min(f64::from(u32::MAX)) as u32);
    let ds = dt / f64::from(n_sub);
    force.clear();
    force.resize(members.len(), [0.0; 3]);
    torque.clear();
    torque.resize(members.len(), [0.0; 3]);
    pushes.clear();
    pushes.resize(links.len(), Push::default());
    for _ in 0..n_sub {
        for (((m, f), t), law) in members
            .iter_mut()
            .zip(force.iter_mut())
            .zip(torque.iter_mut())
            .zip(wall_laws.iter())
        {
            *f = [0.0; 3];
            *t = [0.0; 3];
            if m.body.is_none() {
                continue;
            }
            let (x, p) = (m.position, m.orientation.axis());
            for ((n, y_w, u_w), spring) in walls.iter().zip(m.wall_springs.iter_mut()) {
                let (gap, closest) = m.shape.plane_gap(x, p, *n, [0.0, *y_w, 0.0]);
                let r = sub(closest, x);
                let v_rel = sub(add(m.motion.velocity, cross(m.motion.omega, r)), *u_w);
                let fw = law.force(gap, *n, v_rel, spring, ds);
                *f = add(*f, fw);
                *t = add(*t, cross(r, fw));
            }
        }
        let members_now: &[Member] = members;
        pushes
            .par_iter_mut()
            .zip(histories.par_iter_mut())
            .zip(links.par_iter().zip(pair_laws.par_iter()))
            .with_min_len(LINKS_PER_TASK)
            .for_each(|((push, history), (l, law))| {
                *push = pair_push(members_now, l, law, history, ds);
            });
        for (l, push) in links.iter().zip(pushes.iter()) {
            if push.fallback {
                *fallbacks += 1;
            }
            if !push.touching {
                continue;
            }
            for (k, (f, t)) in l
                .members
                .into_iter()
                .zip(push.force.iter().zip(&push.torque))
            {
                if members[k].body.is_some() {
                    force[k] = add(force[k], *f);
                    torque[k] = add(torque[k], *t);
                }
            }
        }
        for ((m, f), t) in members.iter_mut().zip(force.iter()).zip(torque.iter()) {
            if let Some(body) = &m.body {
                let kick = Impulse {
                    force: scale(ds, *f),
                    torque: scale(ds, *t),
                };
                m.impulse.force = add(m.impulse.force, kick.force);
                m.impulse.torque = add(m.impulse.torque, kick.torque);
                m.motion = add_impulse(body, m.motion, kick);
            }
            m.position = add(m.position, scale(ds, m.motion.velocity));
            m.orientation = m.orientation.rotated_space(m.motion.omega, ds);
        }
    }
    n_sub
}

/// The pair force of one link at the members' sub-stepped positions over a sub-step `ds`
/// (equal and opposite at the midpoint of the witness points; torques about each centre),
/// updating the link's `history`.
fn pair_push(
    members: &[Member],
    l: &Link,
    law: &ContactLaw,
    history: &mut PairState,
    ds: f64,
) -> Push {
    let [ka, kb] = l.members;
    let (a, b) = (&members[ka], &members[kb]);
    let xb = add(b.position, l.offset);
    let mut fallbacks = 0;
    let gap = pair_gap(
        &placed(a.shape, a.position, a.orientation),
        &placed(b.shape, xb, b.orientation),
        law.d_c,
        history,
        &mut fallbacks,
    );
    let fallback = fallbacks > 0;
    let Some(g) = gap else {
        history.spring = [0.0; 3];
        return Push {
            fallback,
            ..Push::default()
        };
    };
    let (ra, rb) = (sub(g.point, a.position), sub(g.point, xb));
    let v_rel = sub(b.motion.at(rb), a.motion.at(ra));
    // the force on j; i takes its opposite
    let fb = law.force(g.gap, g.normal, v_rel, &mut history.spring, ds);
    let fa = scale(-1.0, fb);
    Push {
        touching: true,
        fallback,
        force: [fa, fb],
        torque: [cross(ra, fa), cross(rb, fb)],
    }
}

fn add_impulse(body: &RigidBody, m: RigidMotion, impulse: Impulse) -> RigidMotion {
    let dw = solve_spd(&body.inertia, impulse.torque).expect("inertia checked positive definite");
    RigidMotion {
        velocity: add(m.velocity, scale(1.0 / body.volume, impulse.force)),
        omega: add(m.omega, dw),
    }
}

/// The wall-contact impulse `Δt F_c`, `Δt T_c` over one fluid step, sub-stepped with the
/// hydrodynamic motion frozen (solver.md §5.4): at each sub-step the contacts are evaluated at
/// the sub-stepped centre and orientation, and velocity and angular velocity are updated.
/// `springs` (bottom, top) carry the tangential history from step to step.
#[allow(clippy::too_many_arguments)]
fn wall_impulse(
    contact: &WallContact,
    shape: &Spheroid,
    (body, rho): (&RigidBody, f64),
    (position, orientation): (Vec3, Quaternion),
    springs: &mut [Vec3; 2],
    hydro: RigidMotion,
    dt: f64,
    h: f64,
    ly: f64,
) -> Impulse {
    let law = contact.law(shape, rho, h);
    // cheap exit: no wall within reach over the step (the contacts stay open)
    let gaps = shape.wall_gaps(position[1], orientation.axis(), ly);
    let reach = dt
        * (hydro.velocity[1].abs() + 2.0 * shape.a * (hydro.omega[0].abs() + hydro.omega[2].abs()));
    if gaps.min() > law.d_c + reach {
        *springs = [[0.0; 3]; 2];
        return Impulse::default();
    }
    let n_sub = contact.substeps_for(shape, rho, dt, h);
    let ds = dt / f64::from(n_sub);
    let walls = [
        ([0.0, 1.0, 0.0], -0.5 * ly, [-WALL_SPEED, 0.0, 0.0]),
        ([0.0, -1.0, 0.0], 0.5 * ly, [WALL_SPEED, 0.0, 0.0]),
    ];
    let (mut x, mut q, mut m) = (position, orientation, hydro);
    let mut impulse = Impulse::default();
    for _ in 0..n_sub {
        let p = q.axis();
        let mut force = [0.0; 3];
        let mut torque = [0.0; 3];
        for ((n, y_w, u_w), spring) in walls.iter().zip(springs.iter_mut()) {
            let (gap, closest) = shape.plane_gap(x, p, *n, [0.0, *y_w, 0.0]);
            let r = sub(closest, x);
            let v_rel = sub(add(m.velocity, cross(m.omega, r)), *u_w);
            let f = law.force(gap, *n, v_rel, spring, ds);
            force = add(force, f);
            torque = add(torque, cross(r, f));
        }
        let kick = Impulse {
            force: scale(ds, force),
            torque: scale(ds, torque),
        };
        impulse.force = add(impulse.force, kick.force);
        impulse.torque = add(impulse.torque, kick.torque);
        m = add_impulse(body, m, kick);
        x = add(x, scale(ds, m.velocity));
        q = q.rotated_space(m.omega, ds);
    }
    impulse
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The contact stage as it was before it ran in parallel, kept as the reference: the
    /// clusters one after the other in the order of their first particle, the lone free
    /// particles in scene order between them, and within a cluster's sub-step the pairs one
    /// after the other, each added to its members as it is evaluated.
    mod serial {
        use super::super::*;

        /// A link of the serial walk, with its history's index in the step's pair states.
        #[derive(Debug, Clone, Copy)]
        pub(super) struct SerialLink {
            members: [usize; 2],
            offset: Vec3,
            history: usize,
        }

        impl Particles {
            pub(crate) fn contact_serial(
                &mut self,
                grid: &Grid,
                dt: f64,
                states: &mut [ParticleState],
                pairs: &mut Vec<PairState>,
            ) {
                let ly = grid.ly();
                let (lx, lz) = (grid.nx as f64 * grid.h, grid.nz as f64 * grid.h);
                let count = self.link_candidates(pairs);
                let mut members = Vec::new();
                for p in 0..count {
                    if self.linked[p] {
                        if self.root[p] == p {
                            self.cluster_serial(grid, dt, p, states, pairs, (lx, lz), &mut members);
                        }
                        continue;
                    }
                    let (work, s, spec) = (&mut self.work[p], &mut states[p], &self.specs[p]);
                    if spec.motion != Motion::Free {
                        continue;
                    }
                    let Some(body) = work.body else {
                        debug_assert!(false, "the rigid-body projection runs first");
                        continue;
                    };
                    let rho = spec.density_ratio;
                    let inertial = inertial(&body, rho);
                    let impulse = wall_impulse(
                        &self.contact,
                        &work.shape,
                        (&inertial, rho),
                        (s.position, s.orientation),
                        &mut s.wall_springs,
                        work.next,
                        dt,
                        grid.h,
                        ly,
                    );
                    work.next = add_impulse(&inertial, work.next, impulse);
                }
            }

            /// Sub-steps the cluster whose first particle is `first` ([`cluster_impulse`]) and adds
            /// each free member's impulse to its motion.
            #[allow(clippy::too_many_arguments)]
            fn cluster_serial(
                &mut self,
                grid: &Grid,
                dt: f64,
                first: usize,
                states: &mut [ParticleState],
                pairs: &mut [PairState],
                (lx, lz): (f64, f64),
                members: &mut Vec<Member>,
            ) {
                members.clear();
                for (p, s) in states.iter().enumerate() {
                    if self.root[p] != first {
                        continue;
                    }
                    let (work, spec) = (&self.work[p], &self.specs[p]);
                    let rho = spec.density_ratio;
                    let body = match (spec.motion, work.body) {
                        (Motion::Free, Some(body)) => Some(inertial(&body, rho)),
                        _ => None,
                    };
                    members.push(Member {
                        index: p,
                        shape: work.shape,
                        rho,
                        body,
                        position: s.position,
                        orientation: s.orientation,
                        motion: work.next,
                        wall_springs: s.wall_springs,
                        impulse: Impulse::default(),
                    });
                }
                let mut links = Vec::new();
                for (at, key) in self.search.candidates.iter().enumerate() {
                    if self.root[key.i] != first {
                        continue;
                    }
                    let slot = |p: usize| {
                        members
                            .binary_search_by(|m| m.index.cmp(&p))
                            .expect("both particles of a pair are in its cluster")
                    };
                    links.push(SerialLink {
                        members: [slot(key.i), slot(key.j)],
                        offset: image_offset(
                            key,
                            states[key.i].position,
                            states[key.j].position,
                            lx,
                            lz,
                        ),
                        history: at,
                    });
                }
                cluster_impulse_serial(
                    &self.contact,
                    members,
                    &links,
                    pairs,
                    (dt, grid.h, grid.ly()),
                    &mut self.fallbacks,
                );
                for m in members.iter() {
                    states[m.index].wall_springs = m.wall_springs;
                    if let Some(body) = &m.body {
                        let work = &mut self.work[m.index];
                        work.next = add_impulse(body, work.next, m.impulse);
                    }
                }
            }
        }

        fn cluster_impulse_serial(
            contact: &WallContact,
            members: &mut [Member],
            links: &[SerialLink],
            pairs: &mut [PairState],
            (dt, h, ly): (f64, f64, f64),
            fallbacks: &mut u64,
        ) -> u32 {
            let mass = |m: &Member| m.body.map(|_| m.rho * m.shape.volume());
            let carried = |m: &Member| WallContact::effective_mass(&m.shape, m.rho);
            let walls = [
                ([0.0, 1.0, 0.0], -0.5 * ly, [-WALL_SPEED, 0.0, 0.0]),
                ([0.0, -1.0, 0.0], 0.5 * ly, [WALL_SPEED, 0.0, 0.0]),
            ];
            let wall_laws: Vec<ContactLaw> = members
                .iter()
                .map(|m| contact.law(&m.shape, m.rho, h))
                .collect();
            let pair_laws: Vec<ContactLaw> = links
                .iter()
                .map(|l| {
                    let [a, b] = l.members.map(|k| &members[k]);
                    contact.pair_law((&a.shape, &b.shape), (mass(a), mass(b)), h)
                })
                .collect();
            // the damping rate each free member sees: its walls within reach, its pairs
            let mut rate = vec![0.0; members.len()];
            for ((m, r), law) in members.iter().zip(rate.iter_mut()).zip(&wall_laws) {
                if m.body.is_none() {
                    continue;
                }
                let gaps = m.shape.wall_gaps(m.position[1], m.orientation.axis(), ly);
                let travel = dt * (norm(m.motion.velocity) + m.shape.a * norm(m.motion.omega));
                for gap in [gaps.bottom, gaps.top] {
                    if gap < 2.0 * law.d_c + travel {
                        *r += law.damping_rate(carried(m));
                    }
                }
            }
            for (l, law) in links.iter().zip(&pair_laws) {
                let [a, b] = l.members.map(|k| &members[k]);
                let carried = match (a.body, b.body) {
                    (Some(_), Some(_)) => {
                        let (ca, cb) = (carried(a), carried(b));
                        ca * cb / (ca + cb)
                    }
                    (Some(_), None) => carried(a),
                    _ => carried(b),
                };
                let r = law.damping_rate(carried);
                for k in l.members {
                    if members[k].body.is_some() {
                        rate[k] += r;
                    }
                }
            }
            let fastest = rate.iter().copied().fold(0.0, f64::max);
            // a fluid step is far below 2³² sub-steps; saturate rather than wrap
            let n_sub = contact
                .substeps
                .max(1)
                .max((dt * fastest).ceil().min(f64::from(u32::MAX)) as u32);
            let ds = dt / f64::from(n_sub);
            let mut force = vec![[0.0; 3]; members.len()];
            let mut torque = vec![[0.0; 3]; members.len()];
            for _ in 0..n_sub {
                for (((m, f), t), law) in members
                    .iter_mut()
                    .zip(force.iter_mut())
                    .zip(torque.iter_mut())
                    .zip(&wall_laws)
                {
                    *f = [0.0; 3];
                    *t = [0.0; 3];
                    if m.body.is_none() {
                        continue;
                    }
                    let (x, p) = (m.position, m.orientation.axis());
                    for ((n, y_w, u_w), spring) in walls.iter().zip(m.wall_springs.iter_mut()) {
                        let (gap, closest) = m.shape.plane_gap(x, p, *n, [0.0, *y_w, 0.0]);
                        let r = sub(closest, x);
                        let v_rel = sub(add(m.motion.velocity, cross(m.motion.omega, r)), *u_w);
                        let fw = law.force(gap, *n, v_rel, spring, ds);
                        *f = add(*f, fw);
                        *t = add(*t, cross(r, fw));
                    }
                }
                for (l, law) in links.iter().zip(&pair_laws) {
                    let [ka, kb] = l.members;
                    let (a, b) = (&members[ka], &members[kb]);
                    let xb = add(b.position, l.offset);
                    let history = &mut pairs[l.history];
                    let Some(g) = pair_gap(
                        &placed(a.shape, a.position, a.orientation),
                        &placed(b.shape, xb, b.orientation),
                        law.d_c,
                        history,
                        fallbacks,
                    ) else {
                        history.spring = [0.0; 3];
                        continue;
                    };
                    let (ra, rb) = (sub(g.point, a.position), sub(g.point, xb));
                    let v_rel = sub(b.motion.at(rb), a.motion.at(ra));
                    // the force on j; i takes its opposite
                    let fb = law.force(g.gap, g.normal, v_rel, &mut history.spring, ds);
                    let fa = scale(-1.0, fb);
                    if a.body.is_some() {
                        force[ka] = add(force[ka], fa);
                        torque[ka] = add(torque[ka], cross(ra, fa));
                    }
                    if b.body.is_some() {
                        force[kb] = add(force[kb], fb);
                        torque[kb] = add(torque[kb], cross(rb, fb));
                    }
                }
                for ((m, f), t) in members.iter_mut().zip(&force).zip(&torque) {
                    if let Some(body) = &m.body {
                        let kick = Impulse {
                            force: scale(ds, *f),
                            torque: scale(ds, *t),
                        };
                        m.impulse.force = add(m.impulse.force, kick.force);
                        m.impulse.torque = add(m.impulse.torque, kick.torque);
                        m.motion = add_impulse(body, m.motion, kick);
                    }
                    m.position = add(m.position, scale(ds, m.motion.velocity));
                    m.orientation = m.orientation.rotated_space(m.motion.omega, ds);
                }
            }
            n_sub
        }
    }

    const H: f64 = 1.0 / 32.0;

    fn paper_spheroid() -> Spheroid {
        Spheroid::new(1.0 / 6.0, 1.0 / 24.0).unwrap()
    }

    fn unit(v: Vec3) -> Vec3 {
        scale(1.0 / dot(v, v).sqrt(), v)
    }

    /// A dry particle (no fluid: its hydrodynamic prediction is its own motion) stepped with
    /// the model's kinematics; returns the smallest wall gap seen and the final state.
    fn dry_run(
        contact: &WallContact,
        shape: &Spheroid,
        start: (Vec3, Vec3, RigidMotion),
        dt: f64,
        steps: usize,
    ) -> (f64, ParticleState) {
        let (position, axis, motion) = start;
        let mut s = ParticleState {
            position,
            orientation: Quaternion::from_axis(axis).unwrap(),
            motion,
            multiplier: Vec::new(),
            wall_springs: [[0.0; 3]; 2],
            previous: RigidMotion::default(),
        };
        let mut min_gap = f64::INFINITY;
        for _ in 0..steps {
            let body = RigidBody::analytic(shape, &s.orientation).unwrap();
            let impulse = wall_impulse(
                contact,
                shape,
                (&body, 1.0),
                (s.position, s.orientation),
                &mut s.wall_springs,
                s.motion,
                dt,
                H,
                1.0,
            );
            let next = add_impulse(&body, s.motion, impulse);
            let u = scale(0.5, add(s.motion.velocity, next.velocity));
            let w = scale(0.5, add(s.motion.omega, next.omega));
            s.position = add(s.position, scale(dt, u));
            s.orientation = s.orientation.rotated_space(w, dt);
            s.orientation.renormalize();
            s.motion = next;
            min_gap = min_gap.min(
                shape
                    .wall_gaps(s.position[1], s.orientation.axis(), 1.0)
                    .min(),
            );
        }
        (min_gap, s)
    }

    /// The paper's spheroid, tilted, thrown at the bottom wall at 0.2 (a hundred times the
    /// migration speeds of the validation runs) with a fluid step longer than ten damper
    /// sub-steps: the (heavily over-damped, solver.md §5.3 pitfall 2) contact stops it in the
    /// outer part of the activation layer, and the moving wall then drags and spins it
    /// without ever letting it touch.
    #[test]
    fn a_particle_thrown_at_a_wall_never_touches_it() {
        let shape = paper_spheroid();
        let contact = WallContact::default();
        let dt = 5e-3;
        assert!(contact.substeps_for(&shape, 1.0, dt, H) > contact.substeps);
        let axis = unit([0.6, 0.8, 0.1]);
        let hw = 0.5 - shape.wall_gaps(0.0, axis, 1.0).bottom;
        let start = [0.5, -0.5 + hw + 2.0 * H, 0.5];
        let thrown = RigidMotion {
            velocity: [0.0, -0.2, 0.0],
            omega: [0.0; 3],
        };
        let (min_gap, end) = dry_run(
            &WallContact::default(),
            &shape,
            (start, axis, thrown),
            dt,
            400,
        );
        assert!(min_gap > 0.5 * H, "came within {min_gap:.3e} of the wall");
        assert!(
            end.motion.velocity[0] < 0.0,
            "not dragged by the wall: {:?}",
            end.motion
        );
    }

    /// Without friction a sphere thrown straight at the wall is sent back: it leaves the
    /// activation layer slower than it came, and the spring is reset once the contact opens.
    #[test]
    fn a_sphere_thrown_at_a_frictionless_wall_is_sent_back() {
        let shape = Spheroid::new(0.1, 0.1).unwrap();
        let start = [0.5, -0.5 + 0.1 + 2.0 * H, 0.5];
        let thrown = RigidMotion {
            velocity: [0.0, -0.2, 0.0],
            omega: [0.0; 3],
        };
        let contact = WallContact {
            friction: 0.0,
            ..WallContact::default()
        };
        let (min_gap, s) = dry_run(
            &contact,
            &shape,
            (start, [1.0, 0.0, 0.0], thrown),
            1e-3,
            2000,
        );
        let gap = s.position[1] + 0.5 - 0.1;
        assert!(min_gap > 0.5 * H, "came within {min_gap:.3e}");
        assert!(gap > H, "still in contact at gap {gap:.4e}: {:?}", s.motion);
        assert!(
            s.motion.velocity[1] > 0.0 && s.motion.velocity[1] < 0.2,
            "{:?}",
            s.motion
        );
        assert_eq!(s.motion.omega, [0.0; 3]);
        assert_eq!(s.wall_springs, [[0.0; 3]; 2]);
    }

    /// A sphere resting in contact on the bottom wall, which moves at −½ in x: friction drags
    /// the contact point along, so the sphere starts to move in −x and to spin with ω_z < 0,
    /// and the spring records the slip.
    #[test]
    fn friction_drags_and_spins_a_sphere_resting_on_the_moving_wall() {
        let shape = Spheroid::new(0.1, 0.1).unwrap();
        let start = [0.5, -0.5 + 0.1 + 0.5 * H, 0.5];
        let (_, end) = dry_run(
            &WallContact::default(),
            &shape,
            (start, [1.0, 0.0, 0.0], RigidMotion::default()),
            1e-4,
            1,
        );
        assert!(end.motion.velocity[0] < 0.0, "{:?}", end.motion);
        assert!(end.motion.omega[2] < 0.0, "{:?}", end.motion);
        assert!(
            end.motion.velocity[1] > 0.0,
            "Hertz pushes it off: {:?}",
            end.motion
        );
        assert!(end.wall_springs[0][0] > 0.0, "{:?}", end.wall_springs);
        assert_eq!(end.wall_springs[1], [0.0; 3]);
        // frictionless: no drag, no spin
        let frictionless = WallContact {
            friction: 0.0,
            ..WallContact::default()
        };
        let body =
            RigidBody::analytic(&shape, &Quaternion::from_axis([1.0, 0.0, 0.0]).unwrap()).unwrap();
        let mut springs = [[0.0; 3]; 2];
        let impulse = wall_impulse(
            &frictionless,
            &shape,
            (&body, 1.0),
            (start, Quaternion::from_axis([1.0, 0.0, 0.0]).unwrap()),
            &mut springs,
            RigidMotion::default(),
            1e-4,
            H,
            1.0,
        );
        assert!(impulse.force[1] > 0.0);
        assert_eq!(impulse.force[0], 0.0);
        assert!(
            impulse.torque.iter().all(|t| t.abs() < 1e-18),
            "{:?}",
            impulse.torque
        );
    }

    #[test]
    fn sub_steps_respect_the_damper_limit_and_the_papers_ten() {
        let contact = WallContact::default();
        for shape in [
            paper_spheroid(),
            Spheroid::new(0.125, 0.05).unwrap(),
            Spheroid::new(0.1, 0.1).unwrap(),
        ] {
            let ds_max = contact.substep_max(&shape, 1.0, H);
            // half the explicit limit of the normal damper with the effective mass
            assert!(
                ds_max <= WallContact::effective_mass(&shape, 1.0) / contact.damping(&shape, 1.0)
            );
            for dt in [1e-5, 5e-4, 2e-3, 1e-2, 0.05] {
                let n = contact.substeps_for(&shape, 1.0, dt, H);
                assert!(n >= contact.substeps);
                assert!(
                    dt / f64::from(n) <= ds_max * (1.0 + 1e-12),
                    "dt {dt}: {n} sub-steps"
                );
            }
        }
        // the paper's step at its grid needs no more than its 10 sub-steps of 5e-5... at h = 1/128
        let paper = contact.substeps_for(&paper_spheroid(), 1.0, 5e-4, 1.0 / 128.0);
        assert!((10..=20).contains(&paper), "{paper}");
        // a sphere's effective mass is 2/7 of its mass
        let sphere = Spheroid::new(0.1, 0.1).unwrap();
        let ratio = WallContact::effective_mass(&sphere, 1.0) / sphere.volume();
        assert!((ratio - 2.0 / 7.0).abs() < 1e-15);
    }

    /// Solver.md §5.3's numbers for the paper's spheroid: `k_t = 5514 δ^{1/2}` for a pair
    /// (`R* = r_c/2`), so `8 G* √r_c = 5514 √2` against a wall; `k_n = 4581.4` for a pair.
    #[test]
    fn contact_constants_match_the_design_note() {
        let c = WallContact::default();
        let shape = paper_spheroid();
        let sqrt2 = 2f64.sqrt();
        assert!((c.shear_coefficient(&shape) / sqrt2 - 5514.0).abs() < 1.0);
        assert!((c.stiffness(&shape) / sqrt2 - 4581.4).abs() < 0.5);
    }

    fn law() -> ContactLaw {
        WallContact::default().law(&paper_spheroid(), 1.0, H)
    }

    /// A free member of a dry cluster (no fluid: the "hydrodynamic" motion is its own).
    fn member(
        index: usize,
        shape: Spheroid,
        position: Vec3,
        axis: Vec3,
        motion: RigidMotion,
    ) -> Member {
        let orientation = Quaternion::from_axis(axis).unwrap();
        Member {
            index,
            shape,
            rho: 1.0,
            body: Some(RigidBody::analytic(&shape, &orientation).unwrap()),
            position,
            orientation,
            motion,
            wall_springs: [[0.0; 3]; 2],
            impulse: Impulse::default(),
        }
    }

    fn pair_link() -> (Vec<Link>, Vec<PairState>) {
        let key = PairKey {
            i: 0,
            j: 1,
            image: [0, 0],
        };
        (
            vec![Link {
                members: [0, 1],
                offset: [0.0; 3],
            }],
            vec![PairState::new(key)],
        )
    }

    /// The surface gap of two members now (negative: they overlap, by the support planes
    /// along the last normal).
    fn gap_of(a: &Member, b: &Member, history: &mut PairState) -> f64 {
        let mut fallbacks = 0;
        pair_gap(
            &placed(a.shape, a.position, a.orientation),
            &placed(b.shape, b.position, b.orientation),
            f64::INFINITY,
            history,
            &mut fallbacks,
        )
        .map_or(f64::INFINITY, |g| g.gap)
    }

    /// Two members driven through fluid steps of `dt` by the contact alone, each step
    /// starting from the centres, orientations and motions the last one ended with (the
    /// contact's own sub-stepped trajectory). Returns the smallest gap seen and the members.
    fn dry_collision(mut members: [Member; 2], dt: f64, steps: usize) -> (f64, [Member; 2], u64) {
        let (links, mut pairs) = pair_link();
        let contact = WallContact::default();
        let mut fallbacks = 0;
        let mut min_gap = f64::INFINITY;
        for _ in 0..steps {
            for m in &mut members {
                m.body = Some(RigidBody::analytic(&m.shape, &m.orientation).unwrap());
                m.impulse = Impulse::default();
            }
            cluster_impulse(
                &contact,
                &mut members,
                &links,
                &mut pairs,
                (dt, H, 1.0),
                (&mut ClusterScratch::default(), &mut fallbacks),
            );
            let [a, b] = &members;
            let mut probe = pairs[0];
            min_gap = min_gap.min(gap_of(a, b, &mut probe));
        }
        (min_gap, members, fallbacks)
    }

    /// Head-on pairs of the paper's spheroid (tip to tip, side by side, crossed) at closing
    /// speeds up to 0.4, far above the suspension's: the contact, acting from a gap of
    /// `d_c = h`, stops them before they touch (a peak overlap below 0.05 h would pass; none
    /// happens), sends them apart along the line of centres, and leaves no spring behind.
    #[test]
    fn a_head_on_pair_never_overlaps_by_5_percent_of_h() {
        let shape = paper_spheroid();
        for (axes, speed) in [
            (([1.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 0.2),
            (([0.0, 0.0, 1.0], [0.0, 0.0, 1.0]), 0.2),
            (([0.0, 1.0, 0.0], [0.0, 0.0, 1.0]), 0.05),
            (([1.0, 0.0, 0.0], [1.0, 0.0, 0.0]), 0.01),
        ] {
            let half = shape.half_width(axes.0, [1.0, 0.0, 0.0]);
            let other = shape.half_width(axes.1, [1.0, 0.0, 0.0]);
            let at = |x: f64, axis: Vec3, u: f64| {
                member(
                    0,
                    shape,
                    [x, 0.0, 0.5],
                    axis,
                    RigidMotion {
                        velocity: [u, 0.0, 0.0],
                        omega: [0.0; 3],
                    },
                )
            };
            let start = [
                at(0.5 - half - 1.5 * H, axes.0, speed),
                at(0.5 + other + 1.5 * H, axes.1, -speed),
            ];
            let steps = (6.0 * H / (speed * 1e-3)) as usize + 400;
            let (min_gap, end, fallbacks) = dry_collision(start, 1e-3, steps);
            println!(
                "head-on {axes:?} at ±{speed}: smallest gap {:.4} h, peak overlap {:.4} h",
                min_gap / H,
                (-min_gap / H).max(0.0)
            );
            assert_eq!(fallbacks, 0);
            assert!(
                min_gap > -0.05 * H,
                "{axes:?} at {speed}: overlap {:.3e} h",
                -min_gap / H
            );
            assert!(
                min_gap > 0.0,
                "{axes:?} at {speed}: touched, gap {:.3e} h",
                min_gap / H
            );
            let [a, b] = end;
            assert!(
                a.motion.velocity[0] < 0.0 && b.motion.velocity[0] > 0.0,
                "{axes:?}: not sent apart: {:?} {:?}",
                a.motion,
                b.motion
            );
            assert!(a.motion.velocity[0] > -speed, "{:?}", a.motion);
        }
    }

    /// In a dry oblique collision of two spinning, tilted spheroids with friction, every
    /// fluid step of the contact conserves the linear momentum `Σ M U` and the angular
    /// momentum about the origin `Σ (M X × U + J ω)` to round-off (the pair force acts on
    /// both, equal and opposite, at one contact point), while the collision changes each
    /// particle's momentum by far more.
    #[test]
    fn a_dry_collision_conserves_linear_and_angular_momentum() {
        let shape = paper_spheroid();
        let (links, mut pairs) = pair_link();
        let contact = WallContact::default();
        let mut fallbacks = 0;
        let mut members = [
            member(
                0,
                shape,
                [0.30, 0.02, 0.48],
                unit([0.9, 0.3, 0.2]),
                RigidMotion {
                    velocity: [0.1, 0.01, 0.0],
                    omega: [0.0, 0.5, 1.0],
                },
            ),
            member(
                1,
                shape,
                [0.62, -0.01, 0.52],
                unit([0.2, 0.4, 0.9]),
                RigidMotion {
                    velocity: [-0.1, 0.0, 0.02],
                    omega: [-1.0, 0.0, 0.3],
                },
            ),
        ];
        let momenta = |ms: &[Member; 2]| {
            let mut p = [0.0; 3];
            let mut l = [0.0; 3];
            for m in ms {
                let body = m.body.unwrap();
                p = add(p, scale(body.volume, m.motion.velocity));
                l = add(l, cross(m.position, scale(body.volume, m.motion.velocity)));
                l = add(
                    l,
                    super::super::linalg::mat_vec(&body.inertia, m.motion.omega),
                );
            }
            (p, l)
        };
        let start_p = momenta(&members).0;
        let first_u = members[0].motion.velocity;
        let mut touched = 0;
        for _ in 0..2000 {
            for m in &mut members {
                m.body = Some(RigidBody::analytic(&m.shape, &m.orientation).unwrap());
                m.impulse = Impulse::default();
            }
            let (p0, l0) = momenta(&members);
            cluster_impulse(
                &contact,
                &mut members,
                &links,
                &mut pairs,
                (1e-3, H, 1.0),
                (&mut ClusterScratch::default(), &mut fallbacks),
            );
            let (p1, l1) = momenta(&members);
            for k in 0..3 {
                assert!((p1[k] - p0[k]).abs() < 1e-15, "linear: {p0:?} -> {p1:?}");
                assert!((l1[k] - l0[k]).abs() < 1e-15, "angular: {l0:?} -> {l1:?}");
            }
            if pairs[0].spring != [0.0; 3] {
                touched += 1;
            }
        }
        assert_eq!(fallbacks, 0);
        assert!(touched > 10, "the pair was in contact for {touched} steps");
        let end_p = momenta(&members).0;
        for k in 0..3 {
            assert!(
                (end_p[k] - start_p[k]).abs() < 1e-14,
                "{start_p:?} -> {end_p:?}"
            );
        }
        // the collision changed the first particle's velocity by much more than round-off
        let change = norm(sub(members[0].motion.velocity, first_u));
        assert!(change > 1e-2, "velocity changed by {change:.3e}");
    }

    proptest! {
        /// Whatever the gap, slip and history: the normal force never pulls, the tangential
        /// force stays within Coulomb's cone, the spring stays in the tangent plane, and an
        /// open contact has no force and no history.
        #[test]
        fn the_contact_force_stays_in_coulombs_cone(
            gap in -0.2 * H..1.5 * H,
            v in proptest::array::uniform3(-1.0..1.0f64),
            spring in proptest::array::uniform3(-1e-3..1e-3f64),
            ny in prop_oneof![Just(1.0), Just(-1.0)],
        ) {
            let law = law();
            let n = [0.0, ny, 0.0];
            let mut s = spring;
            let f = law.force(gap, n, v, &mut s, 1e-5);
            let f_n = dot(f, n);
            let f_t = sub(f, scale(f_n, n));
            prop_assert!(f_n >= 0.0);
            prop_assert!(dot(f_t, f_t).sqrt() <= law.mu * f_n * (1.0 + 1e-12) + 1e-300);
            prop_assert!(dot(s, n).abs() <= 1e-18);
            if gap >= law.d_c {
                prop_assert_eq!(f, [0.0; 3]);
                prop_assert_eq!(s, [0.0; 3]);
            }
        }

        /// Sticking (a small slip, no history): the tangential force opposes the slip.
        #[test]
        fn a_sticking_contact_opposes_the_slip(
            gap in 0.0..0.9 * H,
            slip in proptest::array::uniform2(-1e-4..1e-4f64),
        ) {
            let law = law();
            let v = [slip[0], -1e-3, slip[1]];
            let mut s = [0.0; 3];
            let f = law.force(gap, [0.0, 1.0, 0.0], v, &mut s, 1e-5);
            let tangential = f[0] * slip[0] + f[2] * slip[1];
            prop_assert!(tangential <= 0.0);
        }
    }
}
