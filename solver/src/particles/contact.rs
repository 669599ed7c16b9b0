//! The wall-contact stage ([`crate::Stage::WallContact`]): the paper's DEM contact of a free
//! particle with the moving walls (solver.md §5.3–5.4), its law ([`WallContact`]) and the
//! sub-stepped impulse it adds to the rigid-body motion of the step.
//!
//! The stage runs between the rigid-body projection and the correction
//! ([`super::Particles::enforce_rigid_motion`] runs all three): it takes the hydrodynamic
//! motion `Uⁿ⁺¹`, `ωⁿ⁺¹` of the projection and adds the impulse `Δt F_c`, `Δt T_c` of the
//! contacts over the step, so that the new multiplier and the velocity correction see the
//! motion with the collision.

use serde::{Deserialize, Serialize};

use super::linalg::{add, cross, dot, scale, solve_spd, sub};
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
}

fn default_wall_friction() -> f64 {
    0.2
}

impl Default for WallContact {
    fn default() -> Self {
        Self {
            young: 3e4,
            poisson: 0.33,
            activation_cells: 1.0,
            substeps: 10,
            friction: default_wall_friction(),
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

/// The contact law of one particle against a plane, with its constants evaluated.
#[derive(Debug, Clone, Copy)]
struct ContactLaw {
    k_n: f64,
    c_t: f64,
    mass: f64,
    mu: f64,
    d_c: f64,
}

impl ContactLaw {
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
    /// The wall-contact stage: for each free particle, the impulse of its contacts with the
    /// walls over the step (sub-stepped from the centre and orientation at `tⁿ`, the motion of
    /// the rigid-body projection frozen as the hydrodynamic part) is added to that motion
    /// with the particle's own inertia `ρ_r V`, `ρ_r J`; the tangential springs in `states`
    /// carry the history. Other particles are left as the projection left them.
    pub fn wall_contact(&mut self, grid: &Grid, dt: f64, states: &mut [ParticleState]) {
        let ly = grid.ly();
        for ((work, s), spec) in self.work.iter_mut().zip(states.iter_mut()).zip(&self.specs) {
            if spec.motion != Motion::Free {
                continue;
            }
            let Some(body) = work.body else {
                debug_assert!(false, "the rigid-body projection runs first");
                continue;
            };
            let rho = spec.density_ratio;
            // the particle's own inertia ρ_r V, ρ_r J takes the contact impulse
            let inertial = RigidBody {
                volume: rho * body.volume,
                inertia: body.inertia.map(|row| row.map(|x| rho * x)),
            };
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
