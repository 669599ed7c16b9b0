//! The particle stages of the DF/FD step (solver.md §2.3 steps 2, 4–6 and 8; §5.3–5.4 for the
//! wall contact), for neutrally buoyant particles (ρ_r = 1, the paper's cases).
//!
//! Per step, with the nodes at their positions at `tⁿ`:
//! 1. [`Particles::spread_multiplier`]: `f_Eⁿ = Σ_l f_lⁿ ΔV_l δ_h(x − X_lⁿ)`, added by the
//!    model to the fluid predictor.
//! 2. [`Particles::enforce_rigid_motion`] after the projection: interpolate `u*` at the nodes,
//!    the rigid-body projection of `u* − Δt fⁿ` (plus the wall-contact impulse, sub-stepped at
//!    Δt/10), the new multiplier (eq. 11) and the velocity correction (eq. 12).
//! 3. [`Particles::advance`]: `Xⁿ⁺¹ = Xⁿ + Δt(Uⁿ + Uⁿ⁺¹)/2` (wrapped in x and z) and the
//!    orientation rotated by the mean angular velocity (an exact quaternion increment).
//!
//! `fixed-center` particles keep `U = 0` (no translation is integrated); `fixed` ones keep
//! `U = ω = 0`. A single particle does no pair search; pair collisions are not implemented yet,
//! so the planner refuses scenes with more than one particle.

use serde::{Deserialize, Serialize};

use super::linalg::{add, cross, dot, scale, solve_spd, sub};
use super::{Impulse, NodeSet, Quaternion, RigidBody, RigidMotion, Spheroid, Stencils, Vec3};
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
}

/// The paper's DEM wall contact (eqs. 16–20 with the ellipsoid adaptation of solver.md §5.3):
/// Hertz normal force `k_n δ^{3/2}` with `δ = d_c − d` (activated below the gap `d_c = h`,
/// the gap-based choice of pitfall 1), damping `η_n = 2√(M k_n)`, radius `r_c = (a + 2b)/3`,
/// `E = 3·10⁴`, `σ = 0.33`, sub-steps of Δt/10. Tangential friction is not modelled yet.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WallContact {
    /// Young's modulus (dimensionless, units of ρ_f U_c²).
    pub young: f64,
    /// Poisson ratio.
    pub poisson: f64,
    /// Activation gap `d_c` in units of h.
    pub activation_cells: f64,
    /// DEM sub-steps per fluid step.
    pub substeps: u32,
}

impl Default for WallContact {
    fn default() -> Self {
        Self {
            young: 3e4,
            poisson: 0.33,
            activation_cells: 1.0,
            substeps: 10,
        }
    }
}

impl WallContact {
    /// Hertz stiffness `k_n = (4/3) E* √R*` against a plane (R* = r_c, wall of the same material).
    pub fn stiffness(&self, shape: &Spheroid) -> f64 {
        let e_star = 1.0 / (2.0 * (1.0 - self.poisson * self.poisson) / self.young);
        let r_c = (shape.a + 2.0 * shape.b) / 3.0;
        4.0 / 3.0 * e_star * r_c.sqrt()
    }

    /// The paper's damping `η_n = 2√(M k_n)` with `M = V` (ρ_r = 1).
    pub fn damping(&self, shape: &Spheroid) -> f64 {
        2.0 * (shape.volume() * self.stiffness(shape)).sqrt()
    }

    /// Largest fluid step for which the explicit damper of a sub-step is stable:
    /// `Δt/substeps < 2M/η_n`.
    pub fn dt_max(&self, shape: &Spheroid) -> f64 {
        f64::from(self.substeps) * 2.0 * shape.volume() / self.damping(shape)
    }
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
}

/// Scratch of one particle, rebuilt on construction.
#[derive(Debug, Clone)]
struct Work {
    shape: Spheroid,
    nodes: NodeSet,
    dv: Vec<f64>,
    offsets: Vec<Vec3>,
    positions: Vec<Vec3>,
    stencils: Stencils,
    u_tilde: Vec<Vec3>,
    g: Vec<Vec3>,
    delta: Vec<Vec3>,
    /// `Uⁿ`, `ωⁿ`, kept from the rigid-body stage for the kinematics.
    previous: RigidMotion,
}

/// Everything the particles of a scene hold.
#[derive(Debug, Clone)]
pub struct Particles {
    specs: Vec<ParticleSpec>,
    contact: WallContact,
    work: Vec<Work>,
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
    /// Builds the node sets of `specs` at node spacing `spacing · h` and their initial states
    /// (at rest, zero multiplier).
    pub fn new(
        grid: &Grid,
        specs: &[ParticleSpec],
        spacing: f64,
        contact: WallContact,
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
            });
            work.push(Work {
                shape,
                dv: nodes.weights(),
                nodes,
                offsets: Vec::with_capacity(n),
                positions: Vec::with_capacity(n),
                stencils: Stencils::default(),
                u_tilde: vec![[0.0; 3]; n],
                g: vec![[0.0; 3]; n],
                delta: vec![[0.0; 3]; n],
                previous: RigidMotion::default(),
            });
        }
        Ok((
            Self {
                specs: specs.to_vec(),
                contact,
                work,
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

    /// `Uⁿ`, `ωⁿ` of each particle as kept by the last rigid-body stage for the kinematics (a
    /// checkpoint stores them; [`Particles::advance`] reads them within the same step).
    pub fn previous_motions(&self) -> Vec<RigidMotion> {
        self.work.iter().map(|w| w.previous).collect()
    }

    /// Restores what [`Particles::previous_motions`] returned (extra or missing entries are
    /// ignored; the caller checks the count).
    pub fn set_previous_motions(&mut self, previous: &[RigidMotion]) {
        for (w, &m) in self.work.iter_mut().zip(previous) {
            w.previous = m;
        }
    }

    /// Lagrangian nodes of each particle.
    pub fn node_counts(&self) -> Vec<usize> {
        self.work.iter().map(|w| w.nodes.len()).collect()
    }

    /// Bytes of the particle buffers for these node counts: per node the offset, the
    /// multiplier, five scratch vectors, the weight and three 8-point stencils.
    pub fn estimate_bytes(nodes: &[usize]) -> usize {
        let per_node = 7 * 24 + 8 + 3 * std::mem::size_of::<super::Stencil>();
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

    /// Steps 4–6: the rigid-body sub-problem on `u*` (in `u, v, w`), the new multipliers, and
    /// the velocity correction written into `u, v, w`.
    pub fn enforce_rigid_motion(
        &mut self,
        grid: &Grid,
        dt: f64,
        states: &mut [ParticleState],
        u: &mut [f64],
        v: &mut [f64],
        w: &mut [f64],
    ) {
        let ly = grid.ly();
        for ((work, s), spec) in self.work.iter_mut().zip(states.iter_mut()).zip(&self.specs) {
            work.stencils.interpolate(grid, u, v, w, &mut work.u_tilde);
            super::rigid::forcing_target(&work.u_tilde, &s.multiplier, dt, &mut work.g);
            let motion = match spec.motion {
                Motion::Fixed => RigidMotion::default(),
                _ => {
                    let body = RigidBody::discrete(&work.offsets, &work.dv)
                        .expect("node sets have positive volume and inertia");
                    let hydro = body.project(&work.offsets, &work.dv, &work.g, Impulse::default());
                    let mut m = if spec.motion == Motion::Free {
                        let impulse = wall_impulse(
                            &self.contact,
                            &work.shape,
                            &body,
                            s,
                            hydro,
                            dt,
                            grid.h,
                            ly,
                        );
                        add_impulse(&body, hydro, impulse)
                    } else {
                        hydro
                    };
                    if spec.motion == Motion::FixedCenter {
                        m.velocity = [0.0; 3];
                    }
                    m
                }
            };
            // eq. 11 and eq. 12: f ← f + (U + ω×r − ũ)/Δt; u += Δt S(fⁿ⁺¹ − fⁿ)
            for ((d, &r), &ut) in work.delta.iter_mut().zip(&work.offsets).zip(&work.u_tilde) {
                *d = sub(motion.at(r), ut);
            }
            for (f, d) in s.multiplier.iter_mut().zip(&work.delta) {
                *f = add(*f, scale(1.0 / dt, *d));
            }
            work.stencils.spread(grid, &work.delta, &work.dv, u, v, w);
            // the kinematics need Uⁿ; keep it until `advance`
            work.previous = s.motion;
            s.motion = motion;
        }
    }

    /// Step 8: positions and orientations to `tⁿ⁺¹` with the mean of `Uⁿ` and `Uⁿ⁺¹`.
    pub fn advance(&mut self, grid: &Grid, dt: f64, states: &mut [ParticleState]) {
        let (lx, lz) = (grid.nx as f64 * grid.h, grid.nz as f64 * grid.h);
        for (work, s) in self.work.iter().zip(states.iter_mut()) {
            let u_mean = scale(0.5, add(work.previous.velocity, s.motion.velocity));
            let w_mean = scale(0.5, add(work.previous.omega, s.motion.omega));
            let mut x = add(s.position, scale(dt, u_mean));
            x[0] = x[0].rem_euclid(lx);
            x[2] = x[2].rem_euclid(lz);
            s.position = x;
            s.orientation = s.orientation.rotated_space(w_mean, dt);
            s.orientation.renormalize();
        }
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
fn wall_impulse(
    contact: &WallContact,
    shape: &Spheroid,
    body: &RigidBody,
    s: &ParticleState,
    hydro: RigidMotion,
    dt: f64,
    h: f64,
    ly: f64,
) -> Impulse {
    let d_c = contact.activation_cells * h;
    let axis = s.orientation.axis();
    // cheap exit: no wall within reach over the step
    let gaps = shape.wall_gaps(s.position[1], axis, ly);
    let reach = dt
        * (hydro.velocity[1].abs() + 2.0 * shape.a * (hydro.omega[0].abs() + hydro.omega[2].abs()));
    if gaps.min() > d_c + reach {
        return Impulse::default();
    }
    let k_n = contact.stiffness(shape);
    let eta_n = contact.damping(shape);
    let n_sub = contact.substeps.max(1);
    let ds = dt / f64::from(n_sub);
    let (mut x, mut q, mut m) = (s.position, s.orientation, hydro);
    let mut impulse = Impulse::default();
    for _ in 0..n_sub {
        let p = q.axis();
        let mut force = [0.0; 3];
        let mut torque = [0.0; 3];
        for (n, x_w) in [([0.0, 1.0, 0.0], -0.5 * ly), ([0.0, -1.0, 0.0], 0.5 * ly)] {
            let (gap, closest) = shape.plane_gap(x, p, n, [0.0, x_w, 0.0]);
            if gap < d_c {
                let delta = d_c - gap;
                let r = sub(closest, x);
                let v_n = dot(add(m.velocity, cross(m.omega, r)), n);
                let f = scale(k_n * delta.powf(1.5) - eta_n * v_n, n);
                force = add(force, f);
                torque = add(torque, cross(r, f));
            }
        }
        impulse.force = add(impulse.force, scale(ds, force));
        impulse.torque = add(impulse.torque, scale(ds, torque));
        m = add_impulse(
            body,
            m,
            Impulse {
                force: scale(ds, force),
                torque: scale(ds, torque),
            },
        );
        x = add(x, scale(ds, m.velocity));
        q = q.rotated_space(m.omega, ds);
    }
    impulse
}
