//! The particle building blocks (solver.md §§2.3–2.5, 5.2, 6, 7.6, 7.10 items 3, 4, 7):
//! quaternions and the Jeffery orbit, the spheroid node lattice and wall gap, trilinear
//! transfer and the smoother kernels (`roma3`, `peskin4`), and the rigid-body sub-problem.

use shearflow_solver::Grid;
use shearflow_solver::particles::rigid::{discrete_inertia, forcing_target, moments};
use shearflow_solver::particles::{
    Component, Impulse, Kernel, Motion, ParticleSpec, Particles, Quaternion, RigidBody,
    RigidMotion, Spheroid, Stencil, Stencils, Vec3, WallContact, update_multiplier,
};
use std::f64::consts::PI;

// ---------------------------------------------------------------------------------------------
// helpers

/// xorshift64*: deterministic pseudo-random numbers for the tests.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    /// Uniform in [0, 1).
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
    fn vec(&mut self, s: f64) -> Vec3 {
        [self.range(-s, s), self.range(-s, s), self.range(-s, s)]
    }
    fn quaternion(&mut self) -> Quaternion {
        Quaternion::normalized([
            self.range(-1.0, 1.0),
            self.range(-1.0, 1.0),
            self.range(-1.0, 1.0),
            self.range(-1.0, 1.0),
        ])
        .unwrap()
    }
}

fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}

fn dist(a: Vec3, b: Vec3) -> f64 {
    norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

fn unit(a: Vec3) -> Vec3 {
    let n = norm(a);
    [a[0] / n, a[1] / n, a[2] / n]
}

/// The paper's spheroid (solver.md §0): a = 1/6, b = 1/24.
fn paper_spheroid() -> Spheroid {
    Spheroid::new(1.0 / 6.0, 1.0 / 24.0).unwrap()
}

// ---------------------------------------------------------------------------------------------
// quaternions (solver.md §6)

/// Constant ω_space = (0, 0, −½) turns p clockwise in the x–y plane at rate ½ (§0, §6).
#[test]
fn constant_spin_turns_the_axis_clockwise_at_half_rate() {
    let dt = 1e-3;
    let omega = [0.0, 0.0, -0.5];
    for (p0, phi0) in [
        ([1.0, 0.0, 0.0], 0.0),
        ([0.3f64.cos(), 0.3f64.sin(), 0.0], 0.3),
    ] {
        let mut q = Quaternion::from_axis(p0).unwrap();
        let mut q_exact_steps = q;
        for _ in 0..1000 {
            q = q.advance_midpoint(dt, |_| omega);
            q_exact_steps = q_exact_steps.rotated_space(omega, dt);
        }
        for q in [q, q_exact_steps] {
            let p = q.axis();
            let phi = p[1].atan2(p[0]);
            let want = phi0 - 0.5;
            println!("spin: phi(1) = {phi:.12}, exact {want:.12}");
            assert!((phi - want).abs() < 1e-6, "phi = {phi}, want {want}");
            assert!(p[2].abs() < 1e-14);
        }
    }
    // An axis out of the plane keeps p_z and turns its x–y projection the same way.
    let p0 = unit([0.6, 0.2, 0.7]);
    let mut q = Quaternion::from_axis(p0).unwrap();
    for _ in 0..1000 {
        q = q.advance_midpoint(dt, |_| omega);
    }
    let p = q.axis();
    let dphi = p[1].atan2(p[0]) - p0[1].atan2(p0[0]);
    assert!((dphi + 0.5).abs() < 1e-6, "dphi = {dphi}");
    assert!((p[2] - p0[2]).abs() < 1e-12);
}

/// A(q) is orthogonal with det 1, its first row is `axis()`, and it maps space → body.
#[test]
fn a_matrix_is_a_rotation_from_space_to_body() {
    let mut rng = Rng::new(1);
    for _ in 0..100 {
        let q = rng.quaternion();
        let a = q.a_matrix();
        for i in 0..3 {
            for j in 0..3 {
                let aat = dot(a[i], a[j]);
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((aat - want).abs() < 1e-14, "A Aᵀ[{i}][{j}] = {aat}");
            }
        }
        let det = dot(a[0], cross(a[1], a[2]));
        assert!((det - 1.0).abs() < 1e-14, "det = {det}");
        assert_eq!(q.axis(), a[0]);
        let s = rng.vec(1.0);
        let back = q.to_body(q.to_space(s));
        assert!(dist(back, s) < 1e-14);
        assert!(dist(q.to_space([1.0, 0.0, 0.0]), q.axis()) < 1e-15);
    }
}

/// The corrected eq. 13 with ω_b = A ω_space makes a body-fixed vector turn as
/// d/dt(Aᵀ s) = ω_space × Aᵀ s (central finite difference of A along the rate).
#[test]
fn eq13_rate_rotates_body_vectors_with_the_space_angular_velocity() {
    let mut rng = Rng::new(2);
    let eps = 1e-6;
    for _ in 0..50 {
        let q = rng.quaternion();
        let omega = rng.vec(2.0);
        let rate = q.rate(q.to_body(omega));
        let qp = Quaternion {
            q: std::array::from_fn(|i| q.q[i] + eps * rate[i]),
        };
        let qm = Quaternion {
            q: std::array::from_fn(|i| q.q[i] - eps * rate[i]),
        };
        let s = rng.vec(1.0);
        let (xp, xm) = (qp.to_space(s), qm.to_space(s));
        let dx: Vec3 = std::array::from_fn(|i| (xp[i] - xm[i]) / (2.0 * eps));
        let want = cross(omega, q.to_space(s));
        assert!(dist(dx, want) < 1e-8, "{dx:?} vs {want:?}");
    }
}

/// RK4 on the corrected eq. 13 with tiny steps agrees with the exact increments
/// `rotated_space` (constant ω_space) and `rotated_body` (constant ω_body): the product
/// convention derived in the module docs.
#[test]
fn exact_increments_solve_eq13() {
    let mut rng = Rng::new(3);
    for case in 0..2 {
        let q0 = rng.quaternion();
        let omega = rng.vec(3.0);
        let (t, n) = (0.7, 7000);
        let h = t / n as f64;
        // For constant ω_space, ω_b = A(q) ω_space changes with q; for constant ω_body it does not.
        let f = |q: [f64; 4]| {
            let q = Quaternion { q };
            let wb = if case == 0 { q.to_body(omega) } else { omega };
            q.rate(wb)
        };
        let mut q = q0.q;
        for _ in 0..n {
            let k1 = f(q);
            let k2 = f(std::array::from_fn(|i| q[i] + 0.5 * h * k1[i]));
            let k3 = f(std::array::from_fn(|i| q[i] + 0.5 * h * k2[i]));
            let k4 = f(std::array::from_fn(|i| q[i] + h * k3[i]));
            q = std::array::from_fn(|i| {
                q[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            });
        }
        let exact = if case == 0 {
            q0.rotated_space(omega, t)
        } else {
            q0.rotated_body(omega, t)
        };
        for i in 0..4 {
            assert!(
                (q[i] - exact.q[i]).abs() < 1e-11,
                "case {case}: {q:?} vs {:?}",
                exact.q
            );
        }
    }
}

/// `from_axis` gives a unit quaternion with exactly that axis, also for ±e1.
#[test]
fn from_axis_reproduces_the_axis() {
    let mut rng = Rng::new(4);
    let mut axes = vec![
        [1.0, 0.0, 0.0],
        [-1.0, 0.0, 0.0],
        [-1.0, 1e-9, 0.0],
        [0.0, 0.31, 0.95],
        [0.0, 0.0, 1.0],
    ];
    axes.extend((0..50).map(|_| rng.vec(1.0)));
    for p in axes {
        let q = Quaternion::from_axis(p).unwrap();
        let n: f64 = q.q.iter().map(|c| c * c).sum();
        assert!((n - 1.0).abs() < 1e-15);
        assert!(dist(q.axis(), unit(p)) < 1e-12, "{p:?} -> {:?}", q.axis());
    }
    assert!(Quaternion::from_axis([0.0; 3]).is_none());
    assert!(Quaternion::from_axis([f64::NAN, 0.0, 0.0]).is_none());
}

/// Jeffery's dp/dt for simple shear L_xy = 1 (§7.6).
fn jeffery_dp(p: Vec3, lambda: f64) -> Vec3 {
    // W p = (p_y/2, −p_x/2, 0), E p = (p_y/2, p_x/2, 0), p·E·p = p_x p_y.
    let pep = p[0] * p[1];
    [
        0.5 * p[1] + lambda * (0.5 * p[1] - pep * p[0]),
        -0.5 * p[0] + lambda * (0.5 * p[0] - pep * p[1]),
        lambda * (-pep * p[2]),
    ]
}

/// The angular velocity of a Jeffery particle: ω = p × dp/dt + (ω·p) p, ω·p = −p_z/2.
fn jeffery_omega(q: &Quaternion, lambda: f64) -> Vec3 {
    let p = q.axis();
    let w = cross(p, jeffery_dp(p, lambda));
    let s = -0.5 * p[2];
    [w[0] + s * p[0], w[1] + s * p[1], w[2] + s * p[2]]
}

/// C = tanθ √(cos²φ + r² sin²φ)/r.
fn orbit_constant(p: Vec3, r: f64) -> f64 {
    let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
    let (c, s) = (p[0] / rho, p[1] / rho);
    rho / p[2] * (c * c + r * r * s * s).sqrt() / r
}

/// The analytic Jeffery orbit: tan φ = tan ψ / r, ψ = ψ0 − t/(r + 1/r), θ from C (§7.6).
fn jeffery_exact(t: f64, psi0: f64, c: f64, r: f64) -> Vec3 {
    let psi = psi0 - t / (r + 1.0 / r);
    let phi = psi.sin().atan2(r * psi.cos());
    let (s, co) = phi.sin_cos();
    let theta = (c * r / (co * co + r * r * s * s).sqrt()).atan();
    [theta.sin() * co, theta.sin() * s, theta.cos()]
}

struct JefferyRun {
    period: f64,
    c_drift: f64,
    max_p_error: f64,
    p_quarter: Vec3,
}

/// Integrates the Jeffery ODE with the particle's quaternion integrator for one period from
/// p0 = (0, 0.31, 0.95) (normalised).
fn run_jeffery(r: f64, dt: f64) -> JefferyRun {
    let lambda = (r * r - 1.0) / (r * r + 1.0);
    let p0 = unit([0.0, 0.31, 0.95]);
    let c0 = orbit_constant(p0, r);
    let psi0 = PI / 2.0;
    let t_exact = 2.0 * PI * (r + 1.0 / r);
    let mut q = Quaternion::from_axis(p0).unwrap();
    let omega = |q: &Quaternion| jeffery_omega(q, lambda);
    let (mut t, mut phi_prev) = (0.0, PI / 2.0);
    let mut phi_unwrapped = PI / 2.0;
    let target = PI / 2.0 - 2.0 * PI;
    let (mut c_drift, mut max_p_error) = (0.0f64, 0.0f64);
    let mut p_quarter = None;
    let n_quarter = (0.25 * t_exact / dt).floor() as usize;
    let mut step = 0;
    loop {
        if step == n_quarter {
            let rest = 0.25 * t_exact - t;
            p_quarter = Some(q.advance_midpoint(rest, omega).axis());
        }
        q = q.advance_midpoint(dt, omega);
        t += dt;
        step += 1;
        let p = q.axis();
        c_drift = c_drift.max((orbit_constant(p, r) - c0).abs() / c0);
        max_p_error = max_p_error.max(dist(p, jeffery_exact(t, psi0, c0, r)));
        let phi = p[1].atan2(p[0]);
        let mut d = phi - phi_prev;
        if d > PI {
            d -= 2.0 * PI;
        } else if d < -PI {
            d += 2.0 * PI;
        }
        let before = phi_unwrapped;
        phi_unwrapped += d;
        phi_prev = phi;
        if phi_unwrapped <= target {
            let frac = (before - target) / (before - phi_unwrapped);
            let period = t - dt + frac * dt;
            return JefferyRun {
                period,
                c_drift,
                max_p_error,
                p_quarter: p_quarter.unwrap(),
            };
        }
        assert!(t < 2.0 * t_exact, "no period found");
    }
}

/// The Jeffery orbit for r = 4 (the paper's spheroid): period, orbit constant and p(T/4).
#[test]
fn jeffery_orbit_aspect_ratio_4() {
    let r = 4.0;
    let run = run_jeffery(r, 1e-3);
    let t_exact = 2.0 * PI * (r + 1.0 / r);
    let rel = (run.period - t_exact).abs() / t_exact;
    println!(
        "Jeffery r = 4: period {:.6} (exact {t_exact:.6}, rel. error {rel:.2e}), C drift {:.2e}, \
         max |p − p_exact| {:.2e}, p(T/4) = {:.5?}",
        run.period, run.c_drift, run.max_p_error, run.p_quarter
    );
    assert!((t_exact - 26.7035).abs() < 1e-4);
    assert!(rel < 1e-3);
    assert!(run.c_drift < 1e-4);
    assert!(run.max_p_error < 1e-4);
    let want = [0.7938, 0.0, 0.6082];
    assert!(
        dist(run.p_quarter, want) < 1e-4,
        "p(T/4) = {:?}",
        run.p_quarter
    );
    // Second order: halving Δt divides the orbit error by about 4.
    let coarse = run_jeffery(r, 2e-3);
    let order = (coarse.max_p_error / run.max_p_error).log2();
    println!("Jeffery r = 4: observed order {order:.2} (Δt = 2e-3 -> 1e-3)");
    assert!((order - 2.0).abs() < 0.2, "order {order}");
    // The paper's orbit constant (§7.6).
    assert!((orbit_constant(unit([0.0, 0.31, 0.95]), r) - 0.3263).abs() < 5e-5);
}

/// The Jeffery orbit for r = 2.5 (the spheroid of the CI test).
#[test]
fn jeffery_orbit_aspect_ratio_2_5() {
    let r = 2.5;
    let run = run_jeffery(r, 1e-3);
    let t_exact = 2.0 * PI * (r + 1.0 / r);
    let rel = (run.period - t_exact).abs() / t_exact;
    println!(
        "Jeffery r = 2.5: period {:.6} (exact {t_exact:.6}, rel. error {rel:.2e}), C drift {:.2e}, \
         max |p − p_exact| {:.2e}",
        run.period, run.c_drift, run.max_p_error
    );
    assert!(rel < 1e-3);
    assert!(run.c_drift < 1e-4);
    assert!(run.max_p_error < 1e-4);
    // At T/4 the axis is in the flow–vorticity plane (φ = 0) with tan θ = r C.
    let c = orbit_constant(unit([0.0, 0.31, 0.95]), r);
    let th = (r * c).atan();
    assert!(dist(run.p_quarter, [th.sin(), 0.0, th.cos()]) < 1e-5);
}

// ---------------------------------------------------------------------------------------------
// spheroid geometry (solver.md §2.4, §5.2)

/// The node lattice of §2.4 for the paper's spheroid at h = 1/128: node counts and the cell
/// coverage of the table. The table's inertia columns are reproduced with cell-volume weights
/// `ΔV = h_L³` (`J_d(h_L³)/J = J_d(V/N)/J · Σh_L³/V`); with the equal weights `ΔV = V/N` that
/// the same section prescribes (and [`Spheroid::nodes`] uses) the ratios are closer to 1.
#[test]
fn node_lattice_matches_the_table_of_section_2_4() {
    let s = paper_spheroid();
    let h = 1.0 / 128.0;
    let v = s.volume();
    assert!((v - 1.212034e-3).abs() < 1e-9);
    let exact = s.inertia_body();
    // (h_L / h, N_L, Σ h_L³ / V, J_axis ratio, J_trans ratio) as printed in §2.4
    let table = [
        (1.0, 2568, 1.0103, 1.0192, 1.0102),
        (0.75, 6056, 1.0051, 1.0058, 1.0131),
        (0.5, 20312, 0.9989, 0.9977, 0.9994),
    ];
    for (f, n, cov, jx, jt) in table {
        let nodes = s.nodes(f * h).unwrap();
        let j = nodes.inertia_body();
        let (rx, ry, rz) = (j[0][0] / exact[0], j[1][1] / exact[1], j[2][2] / exact[2]);
        let cv = nodes.cell_volume_ratio(v);
        let (tx, ty, tz) = (rx * cv, ry * cv, rz * cv);
        println!(
            "h_L = {f}h: N = {}, Σh_L³/V = {cv:.5}; ΔV = V/N: J_axis ratio {rx:.5}, J_trans {ry:.5} \
             {rz:.5}; ΔV = h_L³: J_axis ratio {tx:.5}, J_trans {ty:.5} {tz:.5}",
            nodes.len()
        );
        assert_eq!(nodes.len(), n);
        assert!((nodes.volume() - v).abs() < 1e-15 * v);
        assert!((cv - cov).abs() < 5e-5, "coverage {cv}");
        assert!((tx - jx).abs() < 5e-5, "axis ratio {tx}");
        assert!(
            (ty - jt).abs() < 5e-5 && (tz - jt).abs() < 5e-5,
            "transverse {ty} {tz}"
        );
        // Symmetric lattice: the body-frame J_d is diagonal, the two transverse moments equal.
        for a in 0..3 {
            for b in 0..3 {
                if a != b {
                    assert!(j[a][b].abs() < 1e-12 * j[0][0]);
                }
            }
        }
        assert!((j[1][1] - j[2][2]).abs() < 1e-13 * j[1][1]);
        // Every node lies inside, with the outer layer retracted.
        assert!(nodes.offsets.iter().all(|&o| s.contains_body(o)));
    }
}

/// A sphere has equal inertia components, analytic (2/5 V b²) and discrete.
#[test]
fn sphere_inertia_is_isotropic() {
    let s = Spheroid::new(0.1, 0.1).unwrap();
    let v = s.volume();
    let j = s.inertia_body();
    for c in j {
        assert!((c - 0.4 * v * 0.01).abs() < 1e-18);
    }
    let nodes = s.nodes(1.0 / 128.0).unwrap();
    let jd = nodes.inertia_body();
    println!(
        "sphere b = 0.1, h_L = 1/128: N = {}, J_d/J = {:.5}",
        nodes.len(),
        jd[0][0] / j[0]
    );
    let aniso = (jd[0][0] - jd[1][1]).abs().max((jd[0][0] - jd[2][2]).abs()) / jd[0][0];
    println!("sphere: max relative difference of the J_d diagonal {aniso:.1e}");
    assert!(aniso < 1e-13, "{jd:?}");
    assert!((jd[0][0] / j[0] - 1.0).abs() < 0.02);
    // Rotating a sphere changes nothing.
    let js = s.inertia_space(&Rng::new(5).quaternion());
    for a in 0..3 {
        for b in 0..3 {
            let want = if a == b { j[0] } else { 0.0 };
            assert!((js[a][b] - want).abs() < 1e-15 * j[0]);
        }
    }
}

/// Invalid semi-axes and spacings are refused.
#[test]
fn invalid_geometry_is_refused() {
    assert!(Spheroid::new(0.1, 0.2).is_err());
    assert!(Spheroid::new(0.1, 0.0).is_err());
    assert!(Spheroid::new(f64::NAN, 0.1).is_err());
    let s = paper_spheroid();
    assert!(s.nodes(0.0).is_err());
    assert!(s.nodes(f64::INFINITY).is_err());
    assert!(s.nodes(0.2).is_err(), "no node inside at spacing 0.2");
}

/// min/max of y over the surface by dense sampling and zoomed re-sampling.
fn surface_y_extremes(s: &Spheroid, c: Vec3, q: &Quaternion) -> (f64, f64) {
    let y = |u: f64, v: f64| {
        let b = [
            s.a * u.cos(),
            s.b * u.sin() * v.cos(),
            s.b * u.sin() * v.sin(),
        ];
        c[1] + q.to_space(b)[1]
    };
    let search = |sign: f64| {
        let (nu, nv) = (200, 400);
        let mut best = (f64::NEG_INFINITY, 0.0, 0.0);
        for i in 0..=nu {
            for j in 0..nv {
                let (u, v) = (PI * i as f64 / nu as f64, 2.0 * PI * j as f64 / nv as f64);
                let f = sign * y(u, v);
                if f > best.0 {
                    best = (f, u, v);
                }
            }
        }
        let mut win = 2.0 * PI / nv as f64;
        for _ in 0..12 {
            let (_, u0, v0) = best;
            for i in -10..=10 {
                for j in -10..=10 {
                    let (u, v) = (u0 + win * i as f64 / 10.0, v0 + win * j as f64 / 10.0);
                    let f = sign * y(u, v);
                    if f > best.0 {
                        best = (f, u, v);
                    }
                }
            }
            win /= 4.0;
        }
        sign * best.0
    };
    (search(-1.0), search(1.0))
}

/// The closed-form wall gaps of §5.2 against brute-force surface sampling.
#[test]
fn wall_gaps_match_surface_sampling() {
    let mut rng = Rng::new(6);
    let ly = 1.0;
    for (k, s) in [
        paper_spheroid(),
        Spheroid::new(0.125, 0.05).unwrap(),
        Spheroid::new(0.1, 0.1).unwrap(),
    ]
    .into_iter()
    .enumerate()
    {
        let mut worst = 0.0f64;
        for _ in 0..12 {
            let q = rng.quaternion();
            let c = [
                rng.range(0.0, 1.0),
                rng.range(-0.3, 0.3),
                rng.range(0.0, 1.0),
            ];
            let p = q.axis();
            let gaps = s.wall_gaps(c[1], p, ly);
            let (ymin, ymax) = surface_y_extremes(&s, c, &q);
            let (bottom, top) = (ymin + 0.5 * ly, 0.5 * ly - ymax);
            worst = worst
                .max((gaps.bottom - bottom).abs())
                .max((gaps.top - top).abs());
            assert!(
                (gaps.bottom - bottom).abs() < 1e-6,
                "{} vs {bottom}",
                gaps.bottom
            );
            assert!((gaps.top - top).abs() < 1e-6, "{} vs {top}", gaps.top);
            assert_eq!(gaps.min(), gaps.bottom.min(gaps.top));
            // The closest point to the bottom wall lies on the surface at height −ly/2 + gap.
            let (g, x) = s.plane_gap(c, p, [0.0, 1.0, 0.0], [0.0, -0.5 * ly, 0.0]);
            assert!((g - gaps.bottom).abs() < 1e-15);
            assert!((x[1] - (-0.5 * ly + g)).abs() < 1e-14);
            let sb = q.to_body([x[0] - c[0], x[1] - c[1], x[2] - c[2]]);
            let e = (sb[0] / s.a).powi(2) + (sb[1] / s.b).powi(2) + (sb[2] / s.b).powi(2);
            assert!(
                (e - 1.0).abs() < 1e-12,
                "closest point off the surface: {e}"
            );
        }
        println!("wall gap, spheroid {k}: max |closed form − sampled| = {worst:.2e}");
    }
    // Axis along y: half-width a; in the x–z plane: b.
    let s = paper_spheroid();
    let g = s.wall_gaps(0.1, [0.0, 1.0, 0.0], ly);
    assert!((g.bottom - (0.6 - s.a)).abs() < 1e-15 && (g.top - (0.4 - s.a)).abs() < 1e-15);
    let g = s.wall_gaps(0.1, unit([1.0, 0.0, 1.0]), ly);
    assert!((g.bottom - (0.6 - s.b)).abs() < 1e-15);
}

// ---------------------------------------------------------------------------------------------
// trilinear transfer (solver.md §2.5)

/// A 7 × 6 × 5 grid with h = 1/6 (ly = 1, so the Couette field is u = y).
fn small_grid() -> Grid {
    Grid::new(7, 6, 5, 1.0 / 6.0)
}

/// Random node positions: anywhere in y (a third within h of a wall), x and z across the
/// periodic seams and beyond the box.
fn random_positions(grid: &Grid, rng: &mut Rng, n: usize) -> Vec<Vec3> {
    let (lx, lz, hy) = (
        grid.nx as f64 * grid.h,
        grid.nz as f64 * grid.h,
        0.5 * grid.ly(),
    );
    (0..n)
        .map(|l| {
            let y = match l % 3 {
                0 => -hy + grid.h * rng.next(),
                1 => hy - grid.h * rng.next(),
                _ => rng.range(-hy, hy),
            };
            let x = match l % 4 {
                0 => grid.h * rng.range(-1.0, 1.0),
                1 => lx + grid.h * rng.range(-1.0, 1.0),
                _ => rng.range(-lx, 2.0 * lx),
            };
            let z = match l % 5 {
                0 => grid.h * rng.range(-1.0, 1.0),
                1 => lz + grid.h * rng.range(-1.0, 1.0),
                _ => rng.range(-lz, 2.0 * lz),
            };
            [x, y, z]
        })
        .collect()
}

fn random_field(rng: &mut Rng, n: usize) -> Vec<f64> {
    (0..n).map(|_| rng.range(-1.0, 1.0)).collect()
}

/// ⟨I u, F⟩_L = ⟨u, S F⟩_E to round-off for each component (the linear part, U_w = 0),
/// including nodes within h of a wall and across the periodic seams.
#[test]
fn interpolation_and_spreading_are_adjoint() {
    let grid = small_grid();
    let mut rng = Rng::new(7);
    let n = 600;
    let pos = random_positions(&grid, &mut rng, n);
    let st = Stencils::new(&grid, &pos);
    let (products, _) = adjointness(&grid, &st, &mut rng, n);
    for (c, (lag, eul, rel)) in products.into_iter().enumerate() {
        println!(
            "adjointness, component {c}: <Iu,F>_L = {lag:.15e}, <u,SF>_E = {eul:.15e}, rel {rel:.1e}"
        );
        assert!(rel < 1e-14, "component {c}: {lag} vs {eul}");
    }
}

/// Per component: `⟨I u, F⟩_L`, `⟨u, S F⟩_E` and their relative difference.
type InnerProducts = [(f64, f64, f64); 3];

/// For random fields and node forces: the [`InnerProducts`], and the spread fields `S F`
/// (u, v, w).
fn adjointness(
    grid: &Grid,
    st: &Stencils,
    rng: &mut Rng,
    n: usize,
) -> (InnerProducts, [Vec<f64>; 3]) {
    let h3 = grid.h.powi(3);
    let (u, v, w) = (
        random_field(rng, grid.cells()),
        random_field(rng, grid.v_len()),
        random_field(rng, grid.cells()),
    );
    let forces: Vec<Vec3> = (0..n).map(|_| rng.vec(1.0)).collect();
    let dv: Vec<f64> = (0..n).map(|_| rng.range(0.5, 1.5) * 1e-3).collect();
    let mut iu = vec![[0.0; 3]; n];
    st.interpolate_linear(grid, &u, &v, &w, &mut iu);
    let (mut su, mut sv, mut sw) = (
        vec![0.0; grid.cells()],
        vec![0.0; grid.v_len()],
        vec![0.0; grid.cells()],
    );
    st.spread(grid, &forces, &dv, &mut su, &mut sv, &mut sw);
    let products = std::array::from_fn(|c| {
        let (field, spread) = [(&u, &su), (&v, &sv), (&w, &sw)][c];
        let lag: f64 = (0..n).map(|l| dv[l] * forces[l][c] * iu[l][c]).sum();
        let eul: f64 = field
            .iter()
            .zip(spread.iter())
            .map(|(a, b)| a * b * h3)
            .sum();
        let scale: f64 = (0..n).map(|l| (dv[l] * forces[l][c]).abs()).sum();
        (lag, eul, (lag - eul).abs() / scale)
    });
    (products, [su, sv, sw])
}

/// Away from the walls, spreading conserves the total force: Σ f_ijk h³ = Σ F_l ΔV_l
/// (nodes across the periodic seams included).
#[test]
fn spreading_conserves_total_force_away_from_walls() {
    let grid = small_grid();
    let h3 = grid.h.powi(3);
    let mut rng = Rng::new(8);
    let n = 300;
    let hy = 0.5 * grid.ly() - grid.h;
    let pos: Vec<Vec3> = random_positions(&grid, &mut rng, n)
        .into_iter()
        .map(|[x, _, z]| [x, rng.range(-hy, hy), z])
        .collect();
    let st = Stencils::new(&grid, &pos);
    let forces: Vec<Vec3> = (0..n).map(|_| rng.vec(1.0)).collect();
    let dv: Vec<f64> = (0..n).map(|_| rng.range(0.5, 1.5) * 1e-3).collect();
    let (mut su, mut sv, mut sw) = (
        vec![0.0; grid.cells()],
        vec![0.0; grid.v_len()],
        vec![0.0; grid.cells()],
    );
    st.spread(&grid, &forces, &dv, &mut su, &mut sv, &mut sw);
    for (c, field) in [&su, &sv, &sw].into_iter().enumerate() {
        let eul: f64 = field.iter().sum::<f64>() * h3;
        let lag: f64 = (0..n).map(|l| forces[l][c] * dv[l]).sum();
        assert!((eul - lag).abs() < 1e-15, "component {c}: {eul} vs {lag}");
    }
}

/// The value of a linear field at each component's own lattice point.
fn sample_linear(grid: &Grid, comp: Component, f: impl Fn(Vec3) -> f64) -> Vec<f64> {
    let h = grid.h;
    let mut out = vec![0.0; comp.field_len(grid)];
    let nyl = if comp == Component::V {
        grid.ny + 1
    } else {
        grid.ny
    };
    for j in 0..nyl {
        for k in 0..grid.nz {
            for i in 0..grid.nx {
                let x = match comp {
                    Component::U => [i as f64 * h, grid.yc(j), (k as f64 + 0.5) * h],
                    Component::V => [(i as f64 + 0.5) * h, grid.yf(j), (k as f64 + 0.5) * h],
                    Component::W => [(i as f64 + 0.5) * h, grid.yc(j), k as f64 * h],
                };
                out[grid.idx(i, j, k)] = f(x);
            }
        }
    }
    out
}

/// Interpolation of a linear field is exact (interior nodes, not straddling the x or z seam,
/// where a linear field is not periodic).
#[test]
fn interpolation_of_a_linear_field_is_exact() {
    let grid = small_grid();
    let mut rng = Rng::new(9);
    let lin = |x: Vec3| 0.3 + 1.7 * x[0] - 0.9 * x[1] + 2.3 * x[2];
    let (lx, lz, hy) = (
        grid.nx as f64 * grid.h,
        grid.nz as f64 * grid.h,
        0.5 * grid.ly(),
    );
    for comp in Component::ALL {
        let field = sample_linear(&grid, comp, lin);
        for _ in 0..200 {
            let x = [
                rng.range(grid.h, lx - grid.h),
                rng.range(-hy + grid.h, hy - grid.h),
                rng.range(grid.h, lz - grid.h),
            ];
            let got = Stencil::new(&grid, comp, x).interpolate(&field);
            assert!(
                (got - lin(x)).abs() < 1e-13,
                "{comp:?} at {x:?}: {got} vs {}",
                lin(x)
            );
        }
    }
}

/// The affine wall term: interpolating the exact Couette field u = y (ly = 1, walls at ±½)
/// gives y at any node, within h of the walls too; w = y + ly/2 (zero at the bottom wall)
/// and v = y + ly/2 (v = 0 on the bottom wall face) are exact in the lower half.
#[test]
fn wall_rules_reproduce_fields_that_satisfy_the_wall_condition() {
    let grid = small_grid();
    assert_eq!(grid.ly(), 1.0);
    let mut rng = Rng::new(10);
    let pos = random_positions(&grid, &mut rng, 600);
    let couette = sample_linear(&grid, Component::U, |x| x[1]);
    let zero_at_bottom = |c| sample_linear(&grid, c, |x: Vec3| x[1] + 0.5);
    let w = zero_at_bottom(Component::W);
    let mut v = zero_at_bottom(Component::V);
    // The wall planes of v are ignored: fill them with garbage.
    let plane = grid.plane();
    let ny = grid.ny;
    let (bottom, rest) = v.split_at_mut(plane);
    for x in bottom.iter_mut().chain(rest[(ny - 1) * plane..].iter_mut()) {
        *x = 1e9;
    }
    let mut worst = 0.0f64;
    for x in &pos {
        let s = Stencil::new(&grid, Component::U, *x);
        let got = s.interpolate(&couette);
        worst = worst.max((got - x[1]).abs());
        assert!((got - x[1]).abs() < 1e-14, "u at {x:?}: {got}");
        let vi = Stencil::new(&grid, Component::V, *x).interpolate(&v);
        assert!(vi.abs() < 10.0, "wall plane of v used at {x:?}");
        if x[1] < 0.0 {
            let wi = Stencil::new(&grid, Component::W, *x).interpolate(&w);
            assert!((wi - (x[1] + 0.5)).abs() < 1e-14, "w at {x:?}: {wi}");
            assert!((vi - (x[1] + 0.5)).abs() < 1e-14, "v at {x:?}: {vi}");
        }
    }
    println!(
        "Couette u = y interpolated at {} nodes: max error {worst:.1e}",
        pos.len()
    );
    // Spreading never writes to the wall planes of v.
    let st = Stencils::new(&grid, &pos);
    let forces = vec![[1.0, 1.0, 1.0]; pos.len()];
    let dv = vec![1e-3; pos.len()];
    let (mut su, mut sv, mut sw) = (
        vec![0.0; grid.cells()],
        vec![0.0; grid.v_len()],
        vec![0.0; grid.cells()],
    );
    st.spread(&grid, &forces, &dv, &mut su, &mut sv, &mut sw);
    assert!(
        sv[..plane]
            .iter()
            .chain(&sv[ny * plane..])
            .all(|&x| x == 0.0)
    );
    assert!(sv.iter().any(|&x| x != 0.0));
}

/// A shift by a period in x or z gives the same stencil; the interpolant of the full
/// velocity adds the wall term only for u.
#[test]
fn stencils_are_periodic_and_reused() {
    let grid = small_grid();
    let (lx, lz) = (grid.nx as f64 * grid.h, grid.nz as f64 * grid.h);
    let mut rng = Rng::new(11);
    let pos = random_positions(&grid, &mut rng, 100);
    let shifted: Vec<Vec3> = pos
        .iter()
        .map(|x| [x[0] + lx, x[1], x[2] - 2.0 * lz])
        .collect();
    let (a, mut b) = (Stencils::new(&grid, &pos), Stencils::new(&grid, &shifted));
    for l in 0..pos.len() {
        for c in Component::ALL {
            let (sa, sb) = (a.get(l, c), b.get(l, c));
            assert_eq!(sa.idx, sb.idx);
            for n in 0..8 {
                assert!((sa.wt[n] - sb.wt[n]).abs() < 1e-12);
            }
            if c != Component::U {
                assert_eq!(sa.wall, 0.0);
            }
        }
    }
    b.update(&grid, &pos);
    assert_eq!(a, b);
    let (u, v, w) = (
        vec![0.0; grid.cells()],
        vec![0.0; grid.v_len()],
        vec![0.0; grid.cells()],
    );
    let mut out = vec![[0.0; 3]; pos.len()];
    a.interpolate(&grid, &u, &v, &w, &mut out);
    for (l, o) in out.iter().enumerate() {
        assert_eq!(o[0], a.get(l, Component::U).wall);
        assert_eq!((o[1], o[2]), (0.0, 0.0));
    }
}

// ---------------------------------------------------------------------------------------------
// every transfer kernel: trilinear (the paper's), roma3, peskin4 (issue 13, point 3)

/// Node positions for the wide kernels: a fifth within 2h of the bottom wall, a fifth within
/// 2h of the top one, a tenth exactly on a wall, a tenth beyond one (clamped onto it), the
/// rest anywhere; x and z across the periodic seams and beyond the box.
fn positions_near_walls(grid: &Grid, rng: &mut Rng, n: usize) -> Vec<Vec3> {
    let (h, hy) = (grid.h, 0.5 * grid.ly());
    random_positions(grid, rng, n)
        .into_iter()
        .enumerate()
        .map(|(l, [x, _, z])| {
            let y = match l % 10 {
                0 | 1 => -hy + 2.0 * h * rng.next(),
                2 | 3 => hy - 2.0 * h * rng.next(),
                4 => -hy,
                5 => hy,
                6 => -hy - 0.3 * h * rng.next(),
                7 => hy + 0.3 * h * rng.next(),
                _ => rng.range(-hy, hy),
            };
            [x, y, z]
        })
        .collect()
}

/// The discrete moment conditions each kernel is built on, at random shifts and at the
/// break points: `Σ_j φ(r − j) = 1` and `Σ_j (r − j) φ(r − j) = 0` for all three;
/// `Σ_j φ(r − j)² = ½` for roma3 and `3/8` for peskin4. Also φ's support and symmetry.
#[test]
fn every_kernel_satisfies_its_moment_conditions() {
    let mut rng = Rng::new(21);
    let mut shifts: Vec<f64> = (0..2000).map(|_| rng.next()).collect();
    shifts.extend([0.0, 0.25, 0.5, 0.75, 1.0 - 1e-12]);
    for kernel in Kernel::ALL {
        let half = 0.5 * kernel.width() as f64;
        assert_eq!(kernel.phi(half), 0.0, "{kernel}: φ at the support's edge");
        assert_eq!(kernel.phi(half + 0.1), 0.0);
        assert_eq!(kernel.phi(-half - 0.1), 0.0);
        let mut worst = [0.0f64; 3];
        for &r in &shifts {
            let (mut m0, mut m1, mut m2) = (0.0, 0.0, 0.0);
            for j in -4..=4 {
                let d = r - f64::from(j);
                let p = kernel.phi(d);
                assert!(p >= 0.0, "{kernel}: φ({d}) = {p}");
                assert_eq!(p, kernel.phi(-d), "{kernel}: φ is even");
                m0 += p;
                m1 += d * p;
                m2 += p * p;
            }
            worst[0] = worst[0].max((m0 - 1.0).abs());
            worst[1] = worst[1].max(m1.abs());
            match kernel {
                Kernel::Roma3 => worst[2] = worst[2].max((m2 - 0.5).abs()),
                Kernel::Peskin4 => worst[2] = worst[2].max((m2 - 0.375).abs()),
                Kernel::Trilinear => {}
            }
        }
        println!(
            "{kernel}: |Σφ − 1| ≤ {:.1e}, |Σ(r−j)φ| ≤ {:.1e}, |Σφ² − C| ≤ {:.1e}",
            worst[0], worst[1], worst[2]
        );
        assert!(worst.iter().all(|&e| e < 1e-14), "{kernel}: {worst:?}");
        assert_eq!(kernel.points(), kernel.width().pow(3));
    }
    // the closed forms at a few points
    assert!((Kernel::Roma3.phi(0.0) - 2.0 / 3.0).abs() < 1e-15);
    assert!((Kernel::Roma3.phi(1.0) - 1.0 / 6.0).abs() < 1e-15);
    assert!((Kernel::Peskin4.phi(0.0) - 0.5).abs() < 1e-15);
    assert!((Kernel::Peskin4.phi(1.0) - 0.25).abs() < 1e-15);
    assert_eq!(Kernel::Trilinear.phi(0.25), 0.75);
}

/// ⟨I u, F⟩_L = ⟨u, S F⟩_E to round-off for every kernel and component, with nodes within 2h
/// of a wall, on it and beyond it, and across the periodic seams; on the 7 × 6 × 5 grid and on
/// a 3 × 4 × 4 one (fewer cells in x than the wide stencils have points: indices repeat).
#[test]
fn interpolation_and_spreading_are_adjoint_for_every_kernel() {
    for grid in [small_grid(), Grid::new(3, 4, 4, 0.25)] {
        for kernel in Kernel::ALL {
            let mut rng = Rng::new(22);
            let n = 800;
            let pos = positions_near_walls(&grid, &mut rng, n);
            let st = Stencils::with_kernel(&grid, kernel, &pos);
            assert_eq!((st.kernel(), st.len()), (kernel, n));
            assert_eq!(st.get(0, Component::U).idx.len(), kernel.points());
            let (products, [_, sv, _]) = adjointness(&grid, &st, &mut rng, n);
            for (c, (lag, eul, rel)) in products.into_iter().enumerate() {
                println!(
                    "{kernel}, {}x{}x{}, component {c}: <Iu,F>_L - <u,SF>_E rel {rel:.1e}",
                    grid.nx, grid.ny, grid.nz
                );
                assert!(rel < 1e-14, "{kernel}, component {c}: {lag} vs {eul}");
            }
            // the wall planes of v are never written
            let plane = grid.plane();
            assert!(
                sv[..plane]
                    .iter()
                    .chain(&sv[grid.ny * plane..])
                    .all(|&x| x == 0.0),
                "{kernel}"
            );
        }
    }
}

/// Away from the walls (2h or more) every stencil's weights sum to 1 and carry no wall term,
/// so spreading conserves the total force: Σ f_ijk h³ = Σ F_l ΔV_l.
#[test]
fn weights_sum_to_one_away_from_the_walls_for_every_kernel() {
    let grid = small_grid();
    let h3 = grid.h.powi(3);
    let hy = 0.5 * grid.ly() - 2.0 * grid.h;
    for kernel in Kernel::ALL {
        let mut rng = Rng::new(23);
        let n = 300;
        let pos: Vec<Vec3> = random_positions(&grid, &mut rng, n)
            .into_iter()
            .map(|[x, _, z]| [x, rng.range(-hy, hy), z])
            .collect();
        let st = Stencils::with_kernel(&grid, kernel, &pos);
        let mut worst = 0.0f64;
        for l in 0..n {
            for c in Component::ALL {
                let s = st.get(l, c);
                let sum: f64 = s.wt.iter().sum();
                worst = worst.max((sum - 1.0).abs());
                assert_eq!(s.wall, 0.0, "{kernel} {c:?} at {:?}", pos[l]);
                assert!(s.wt.iter().all(|&w| w >= 0.0), "{kernel}: no folded weight");
            }
        }
        assert!(worst < 1e-14, "{kernel}: |Σ w − 1| = {worst:.1e}");
        let forces: Vec<Vec3> = (0..n).map(|_| rng.vec(1.0)).collect();
        let dv: Vec<f64> = (0..n).map(|_| rng.range(0.5, 1.5) * 1e-3).collect();
        let (mut su, mut sv, mut sw) = (
            vec![0.0; grid.cells()],
            vec![0.0; grid.v_len()],
            vec![0.0; grid.cells()],
        );
        st.spread(&grid, &forces, &dv, &mut su, &mut sv, &mut sw);
        for (c, field) in [&su, &sv, &sw].into_iter().enumerate() {
            let eul: f64 = field.iter().sum::<f64>() * h3;
            let lag: f64 = (0..n).map(|l| forces[l][c] * dv[l]).sum();
            assert!((eul - lag).abs() < 1e-15, "{kernel} {c}: {eul} vs {lag}");
        }
    }
}

/// Every kernel interpolates a linear field exactly away from the walls (2h) and from the x
/// and z seams (where a linear field is not periodic); near the walls, a linear field that
/// satisfies the wall condition (Couette u = y; w = v = y + ly/2, zero at the bottom wall,
/// in the lower half) is reproduced exactly by the mirror rule, on the walls and beyond them
/// too; the wall planes of v are never read.
#[test]
fn every_kernel_interpolates_linear_fields_exactly() {
    let grid = small_grid();
    let (h, lx, lz, hy) = (
        grid.h,
        grid.nx as f64 * grid.h,
        grid.nz as f64 * grid.h,
        0.5 * grid.ly(),
    );
    let lin = |x: Vec3| 0.3 + 1.7 * x[0] - 0.9 * x[1] + 2.3 * x[2];
    let fields = |f: &dyn Fn(Vec3) -> f64| {
        (
            sample_linear(&grid, Component::U, f),
            sample_linear(&grid, Component::V, f),
            sample_linear(&grid, Component::W, f),
        )
    };
    let (lu, lv, lw) = fields(&lin);
    let couette = sample_linear(&grid, Component::U, |x| x[1]);
    let (_, mut zv, zw) = fields(&|x: Vec3| x[1] + 0.5);
    let plane = grid.plane();
    zv[..plane].fill(1e9);
    zv[grid.ny * plane..].fill(1e9);
    for kernel in Kernel::ALL {
        let mut rng = Rng::new(24);
        let inner: Vec<Vec3> = (0..300)
            .map(|_| {
                [
                    rng.range(2.0 * h, lx - 2.0 * h),
                    rng.range(-hy + 2.0 * h, hy - 2.0 * h),
                    rng.range(2.0 * h, lz - 2.0 * h),
                ]
            })
            .collect();
        let st = Stencils::with_kernel(&grid, kernel, &inner);
        let mut out = vec![[0.0; 3]; inner.len()];
        st.interpolate(&grid, &lu, &lv, &lw, &mut out);
        for (x, o) in inner.iter().zip(&out) {
            for c in 0..3 {
                assert!(
                    (o[c] - lin(*x)).abs() < 1e-13,
                    "{kernel}, component {c} at {x:?}: {} vs {}",
                    o[c],
                    lin(*x)
                );
            }
        }
        let near = positions_near_walls(&grid, &mut rng, 600);
        let st = Stencils::with_kernel(&grid, kernel, &near);
        let mut out = vec![[0.0; 3]; near.len()];
        st.interpolate(&grid, &couette, &zv, &zw, &mut out);
        let mut worst = 0.0f64;
        for (x, o) in near.iter().zip(&out) {
            let y = x[1].clamp(-hy, hy);
            worst = worst.max((o[0] - y).abs());
            assert!((o[0] - y).abs() < 1e-14, "{kernel}: u at {x:?}: {}", o[0]);
            assert!(o[1].abs() < 10.0, "{kernel}: wall plane of v read at {x:?}");
            if y < 0.0 {
                assert!((o[1] - (y + 0.5)).abs() < 1e-14, "{kernel}: v at {x:?}");
                assert!((o[2] - (y + 0.5)).abs() < 1e-14, "{kernel}: w at {x:?}");
            }
        }
        println!("{kernel}: Couette u = y at nodes near the walls, max error {worst:.1e}");
    }
}

/// The rigid-body stage (interpolation, projection, new multiplier, correction) through each
/// kernel, on the paper's spheroid at 32 cells away from the walls and seams:
/// * a fluid in rigid motion U + ω × (x − X) gives back that U and ω to round-off and is left
///   unchanged (the correction is zero), with zero multiplier;
/// * from a random fluid, the correction spreads no net force and no net torque about the
///   centre (the projection residual has neither, and the kernel's moment conditions carry
///   both to the grid exactly); the corrected field's node velocities move toward the rigid
///   motion.
#[test]
fn rigid_projection_through_every_kernel() {
    let n = 32;
    let grid = Grid::new(n, n, n, 1.0 / n as f64);
    let h3 = grid.h.powi(3);
    let centre = [0.5, 0.03, 0.5];
    let spec = ParticleSpec {
        a: 1.0 / 6.0,
        b: 1.0 / 24.0,
        position: centre,
        axis: unit([0.3, 0.5, 0.8]),
        motion: Motion::Free,
        density_ratio: 1.0,
    };
    let dt = 1e-3;
    let rigid = RigidMotion {
        velocity: [0.2, -0.1, 0.05],
        omega: [0.3, -0.7, 0.4],
    };
    let rigid_field = |comp: Component| {
        sample_linear(&grid, comp, |x: Vec3| {
            rigid.at([x[0] - centre[0], x[1] - centre[1], x[2] - centre[2]])[comp as usize]
        })
    };
    for kernel in Kernel::ALL {
        let (mut particles, mut states) =
            Particles::new(&grid, &[spec], 1.0, WallContact::default(), kernel).unwrap();
        let (mut fu, mut fv, mut fw) = (
            vec![0.0; grid.cells()],
            vec![0.0; grid.v_len()],
            vec![0.0; grid.cells()],
        );
        particles.spread_multiplier(&grid, &states, &mut fu, &mut fv, &mut fw);
        assert!(fu.iter().chain(&fv).chain(&fw).all(|&f| f == 0.0));
        let (u0, v0, w0) = (
            rigid_field(Component::U),
            rigid_field(Component::V),
            rigid_field(Component::W),
        );
        let (mut u, mut v, mut w) = (u0.clone(), v0.clone(), w0.clone());
        particles.enforce_rigid_motion(
            &grid,
            dt,
            &mut states,
            &mut Vec::new(),
            &mut u,
            &mut v,
            &mut w,
        );
        let m = states[0].motion;
        let e = dist(m.velocity, rigid.velocity).max(dist(m.omega, rigid.omega));
        println!("{kernel}: rigid motion recovered to {e:.1e}");
        assert!(e < 1e-12, "{kernel}: {m:?} vs {rigid:?}");
        let change = u
            .iter()
            .zip(&u0)
            .chain(v.iter().zip(&v0))
            .chain(w.iter().zip(&w0))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            change < 1e-13,
            "{kernel}: the correction moved the field by {change:.1e}"
        );
        assert!(
            states[0].multiplier.iter().all(|f| norm(*f) < 1e-9),
            "{kernel}: multiplier of a rigid fluid"
        );

        // a random fluid
        let (mut particles, mut states) =
            Particles::new(&grid, &[spec], 1.0, WallContact::default(), kernel).unwrap();
        particles.spread_multiplier(&grid, &states, &mut fu, &mut fv, &mut fw);
        let mut rng = Rng::new(25);
        let (u0, v0, w0) = (
            random_field(&mut rng, grid.cells()),
            random_field(&mut rng, grid.v_len()),
            random_field(&mut rng, grid.cells()),
        );
        let (mut u, mut v, mut w) = (u0.clone(), v0.clone(), w0.clone());
        particles.enforce_rigid_motion(
            &grid,
            dt,
            &mut states,
            &mut Vec::new(),
            &mut u,
            &mut v,
            &mut w,
        );
        // net force and torque (about the centre) of the correction on the grid
        let (mut force, mut torque, mut size) = ([0.0; 3], [0.0; 3], 0.0);
        let h = grid.h;
        for (comp, new, old) in [
            (Component::U, &u, &u0),
            (Component::V, &v, &v0),
            (Component::W, &w, &w0),
        ] {
            let c = comp as usize;
            let planes = if comp == Component::V { n + 1 } else { n };
            for j in 0..planes {
                for k in 0..n {
                    for i in 0..n {
                        let x = match comp {
                            Component::U => [i as f64 * h, grid.yc(j), (k as f64 + 0.5) * h],
                            Component::V => {
                                [(i as f64 + 0.5) * h, grid.yf(j), (k as f64 + 0.5) * h]
                            }
                            Component::W => [(i as f64 + 0.5) * h, grid.yc(j), k as f64 * h],
                        };
                        let d = (new[grid.idx(i, j, k)] - old[grid.idx(i, j, k)]) * h3;
                        let mut f = [0.0; 3];
                        f[c] = d;
                        let r = [x[0] - centre[0], x[1] - centre[1], x[2] - centre[2]];
                        let t = cross(r, f);
                        for a in 0..3 {
                            force[a] += f[a];
                            torque[a] += t[a];
                        }
                        size += d.abs() * (1.0 + norm(r));
                    }
                }
            }
        }
        println!(
            "{kernel}: correction of a random field: |net force| {:.1e}, |net torque| {:.1e} (scale {size:.1e})",
            norm(force),
            norm(torque)
        );
        assert!(size > 1e-6, "{kernel}: the correction did something");
        assert!(norm(force) < 1e-13 * size, "{kernel}: net force {force:?}");
        assert!(
            norm(torque) < 1e-13 * size,
            "{kernel}: net torque {torque:?}"
        );
        // the corrected node velocities are closer to the rigid motion than before
        let nodes = Spheroid::new(spec.a, spec.b)
            .unwrap()
            .nodes(grid.h)
            .unwrap();
        let mut offsets = Vec::new();
        nodes.offsets_space(&states[0].orientation, &mut offsets);
        let pos: Vec<Vec3> = offsets
            .iter()
            .map(|r| [centre[0] + r[0], centre[1] + r[1], centre[2] + r[2]])
            .collect();
        let st = Stencils::with_kernel(&grid, kernel, &pos);
        let misfit = |u: &[f64], v: &[f64], w: &[f64]| {
            let mut out = vec![[0.0; 3]; pos.len()];
            st.interpolate(&grid, u, v, w, &mut out);
            out.iter()
                .zip(&offsets)
                .map(|(o, &r)| dist(*o, states[0].motion.at(r)).powi(2))
                .sum::<f64>()
        };
        let (before, after) = (misfit(&u0, &v0, &w0), misfit(&u, &v, &w));
        println!("{kernel}: node misfit to the rigid motion {before:.3e} -> {after:.3e}");
        assert!(after < before, "{kernel}: {before} -> {after}");
    }
}

// ---------------------------------------------------------------------------------------------
// rigid-body sub-problem (solver.md §2.3 steps 4–5)

/// Space-frame node offsets of the paper's spheroid at a random orientation.
fn paper_nodes(q: &Quaternion) -> (Vec<Vec3>, Vec<f64>) {
    let nodes = paper_spheroid().nodes(1.0 / 128.0).unwrap();
    let mut r = Vec::new();
    nodes.offsets_space(q, &mut r);
    (r, nodes.weights())
}

/// A rigid field U + ω × r sampled at the nodes is reproduced exactly (discrete V_d, J_d).
#[test]
fn rigid_field_is_reproduced_exactly() {
    let mut rng = Rng::new(12);
    let mut worst = 0.0f64;
    for _ in 0..8 {
        let q = rng.quaternion();
        let (r, dv) = paper_nodes(&q);
        let body = RigidBody::discrete(&r, &dv).unwrap();
        let m = RigidMotion {
            velocity: rng.vec(1.0),
            omega: rng.vec(1.0),
        };
        let g: Vec<Vec3> = r.iter().map(|&r| m.at(r)).collect();
        let got = body.project(&r, &dv, &g, Impulse::default());
        let e = dist(got.velocity, m.velocity).max(dist(got.omega, m.omega));
        worst = worst.max(e);
        assert!(e < 1e-13, "{got:?} vs {m:?}");
    }
    println!("rigid field reproduced: max error {worst:.1e}");
    // The discrete inertia of the rotated nodes is Aᵀ J_d,body A.
    let q = rng.quaternion();
    let (r, dv) = paper_nodes(&q);
    let nodes = paper_spheroid().nodes(1.0 / 128.0).unwrap();
    let jb = nodes.inertia_body();
    let js = discrete_inertia(&r, dv[0]);
    let a = q.a_matrix();
    for i in 0..3 {
        for j in 0..3 {
            let want: f64 = (0..3).map(|k| a[k][i] * jb[k][k] * a[k][j]).sum();
            assert!((js[i][j] - want).abs() < 1e-12 * jb[0][0]);
        }
    }
}

/// The projection is idempotent and its residual has zero force and torque moments
/// (the L² projection onto rigid motions).
#[test]
fn projection_is_idempotent() {
    let mut rng = Rng::new(13);
    let q = rng.quaternion();
    let (r, dv) = paper_nodes(&q);
    let body = RigidBody::discrete(&r, &dv).unwrap();
    let g: Vec<Vec3> = r.iter().map(|_| rng.vec(1.0)).collect();
    let m1 = body.project(&r, &dv, &g, Impulse::default());
    let g1: Vec<Vec3> = r.iter().map(|&r| m1.at(r)).collect();
    let m2 = body.project(&r, &dv, &g1, Impulse::default());
    assert!(
        dist(m1.velocity, m2.velocity) < 1e-14 && dist(m1.omega, m2.omega) < 1e-12,
        "{m1:?} vs {m2:?}"
    );
    let res: Vec<Vec3> = g
        .iter()
        .zip(&g1)
        .map(|(a, b)| [a[0] - b[0], a[1] - b[1], a[2] - b[2]])
        .collect();
    let (f, t) = moments(&r, &dv, &res);
    let v: f64 = dv.iter().sum();
    assert!(
        norm(f) < 1e-15 * v * 100.0,
        "force moment of residual {f:?}"
    );
    assert!(
        norm(t) < 1e-16 * v * 100.0,
        "torque moment of residual {t:?}"
    );
    // An impulse adds ΔtF/V and J⁻¹ΔtT.
    let imp = Impulse {
        force: [1e-3, 0.0, 0.0],
        torque: [0.0, 0.0, 1e-6],
    };
    let m3 = body.project(&r, &dv, &g1, imp);
    assert!((m3.velocity[0] - m1.velocity[0] - 1e-3 / v).abs() < 1e-12);
    let jw: Vec3 = std::array::from_fn(|i| {
        dot(
            body.inertia[i],
            [
                m3.omega[0] - m1.omega[0],
                m3.omega[1] - m1.omega[1],
                m3.omega[2] - m1.omega[2],
            ],
        )
    });
    assert!(dist(jw, imp.torque) < 1e-15);
}

/// The general-ρ_r formulas: ρ_r = 1 is the simple projection; a steady rigid motion with ω
/// along a principal axis is a fixed point for any ρ_r; a fluid at rest decelerates a heavy
/// particle by (ρ_r − 1)/ρ_r; the gyroscopic term matches its definition.
#[test]
fn general_density_ratio_formulas() {
    let mut rng = Rng::new(14);
    let q = rng.quaternion();
    let (r, dv) = paper_nodes(&q);
    let discrete = RigidBody::discrete(&r, &dv).unwrap();
    let analytic = RigidBody::analytic(&paper_spheroid(), &q).unwrap();
    let dt = 5e-4;
    let g: Vec<Vec3> = r.iter().map(|_| rng.vec(1.0)).collect();
    let prev = RigidMotion {
        velocity: rng.vec(1.0),
        omega: rng.vec(1.0),
    };
    let imp = Impulse {
        force: rng.vec(1e-3),
        torque: rng.vec(1e-6),
    };
    for body in [discrete, analytic] {
        let a = body.project(&r, &dv, &g, imp);
        let b = body.advance(1.0, &prev, dt, &r, &dv, &g, imp);
        assert!(dist(a.velocity, b.velocity) < 1e-15 * norm(a.velocity).max(1.0));
        assert!(dist(a.omega, b.omega) < 1e-14 * norm(a.omega).max(1.0));
    }
    // Fixed point: ω along the axis p (a principal axis, so ω × J ω = 0).
    let steady = RigidMotion {
        velocity: rng.vec(1.0),
        omega: {
            let p = q.axis();
            [0.7 * p[0], 0.7 * p[1], 0.7 * p[2]]
        },
    };
    let gs: Vec<Vec3> = r.iter().map(|&r| steady.at(r)).collect();
    for rho in [0.5, 2.0, 10.0] {
        let m = discrete.advance(rho, &steady, dt, &r, &dv, &gs, Impulse::default());
        assert!(
            dist(m.velocity, steady.velocity) < 1e-13 && dist(m.omega, steady.omega) < 1e-12,
            "ρ_r = {rho}: {m:?}"
        );
    }
    // Fluid at rest (g = 0), ρ_r = 2: U and (for a sphere, no gyroscopic term) ω halve.
    let sphere = Spheroid::new(0.1, 0.1).unwrap();
    let sn = sphere.nodes(1.0 / 64.0).unwrap();
    let mut rs = Vec::new();
    sn.offsets_space(&q, &mut rs);
    let dvs = sn.weights();
    let sb = RigidBody::discrete(&rs, &dvs).unwrap();
    let zero = vec![[0.0; 3]; rs.len()];
    let m = sb.advance(2.0, &prev, dt, &rs, &dvs, &zero, Impulse::default());
    assert!(dist(m.velocity, prev.velocity.map(|c| 0.5 * c)) < 1e-15);
    assert!(dist(m.omega, prev.omega.map(|c| 0.5 * c)) < 1e-13);
    // Spheroid, g = 0: ρ J ω' = (ρ − 1)(J ω − Δt ω × J ω).
    let rho = 3.0;
    let m = discrete.advance(
        rho,
        &prev,
        dt,
        &r,
        &dv,
        &vec![[0.0; 3]; r.len()],
        Impulse::default(),
    );
    let jw: Vec3 = std::array::from_fn(|i| dot(discrete.inertia[i], prev.omega));
    let rhs: Vec3 = std::array::from_fn(|i| (rho - 1.0) * (jw[i] - dt * cross(prev.omega, jw)[i]));
    let lhs: Vec3 = std::array::from_fn(|i| rho * dot(discrete.inertia[i], m.omega));
    assert!(
        dist(lhs, rhs) < 1e-15 * norm(rhs) * 10.0,
        "{lhs:?} vs {rhs:?}"
    );
}

/// The new multiplier (eq. 11) makes the corrected node velocity rigid, and for ρ_r = 1 without
/// collisions the total force and torque of the multiplier vanish (eqs. 4–5 with ρ_r = 1).
#[test]
fn new_multiplier_makes_the_node_velocity_rigid() {
    let mut rng = Rng::new(15);
    let q = rng.quaternion();
    let (r, dv) = paper_nodes(&q);
    let body = RigidBody::discrete(&r, &dv).unwrap();
    let dt = 5e-4;
    let u_tilde: Vec<Vec3> = r.iter().map(|_| rng.vec(1.0)).collect();
    let f_old: Vec<Vec3> = r.iter().map(|_| rng.vec(10.0)).collect();
    let mut g = vec![[0.0; 3]; r.len()];
    forcing_target(&u_tilde, &f_old, dt, &mut g);
    let m = body.project(&r, &dv, &g, Impulse::default());
    let mut f = f_old.clone();
    update_multiplier(&m, &r, &u_tilde, dt, &mut f);
    for l in 0..r.len() {
        let corrected: Vec3 = std::array::from_fn(|i| u_tilde[l][i] + dt * (f[l][i] - f_old[l][i]));
        assert!(dist(corrected, m.at(r[l])) < 1e-13);
    }
    let (force, torque) = moments(&r, &dv, &f);
    let v: f64 = dv.iter().sum();
    println!(
        "multiplier: |Σ ΔV f| = {:.1e}, |Σ ΔV r × f| = {:.1e}",
        norm(force),
        norm(torque)
    );
    assert!(norm(force) < 1e-12 * v * 10.0, "{force:?}");
    assert!(norm(torque) < 1e-13 * v, "{torque:?}");
    // A rigid ũ with f = 0 leaves f = 0.
    let rigid: Vec<Vec3> = r.iter().map(|&r| m.at(r)).collect();
    let mut f0 = vec![[0.0; 3]; r.len()];
    let m0 = body.project(&r, &dv, &rigid, Impulse::default());
    update_multiplier(&m0, &r, &rigid, dt, &mut f0);
    assert!(f0.iter().all(|f| norm(*f) < 1e-9));
}

/// Degenerate inputs are refused.
#[test]
fn degenerate_rigid_bodies_are_refused() {
    assert!(RigidBody::new(0.0, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).is_err());
    // All nodes on one line: J is singular.
    let r = vec![[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]];
    assert!(RigidBody::discrete(&r, &[1.0, 1.0]).is_err());
}

/// `Particles::spread_rows` names every x-row the spread writes to: after a spread of non-zero
/// multipliers (from the rigid stage on a random fluid) into zeroed fields, the forcing is zero
/// on every other row, for each kernel, with the particle near the lower wall (the mirror fold)
/// and across the periodic seams in x and z; the rows come sorted and without repeats. The step
/// clears and adds the forcing on these rows only.
#[test]
fn the_spread_writes_only_the_rows_it_names() {
    let n = 24;
    let grid = Grid::new(n, n, n, 1.0 / n as f64);
    let spec = ParticleSpec {
        a: 1.0 / 6.0,
        b: 1.0 / 16.0,
        position: [0.02, -0.4, 0.97],
        axis: unit([0.6, 0.2, 0.7]),
        motion: Motion::Free,
        density_ratio: 1.0,
    };
    for kernel in Kernel::ALL {
        let (mut particles, mut states) =
            Particles::new(&grid, &[spec], 1.0, WallContact::default(), kernel).unwrap();
        let mut rng = Rng::new(7);
        let (mut u, mut v, mut w) = (
            random_field(&mut rng, grid.cells()),
            random_field(&mut rng, grid.v_len()),
            random_field(&mut rng, grid.cells()),
        );
        let mut f = [
            vec![0.0; grid.cells()],
            vec![0.0; grid.v_len()],
            vec![0.0; grid.cells()],
        ];
        {
            // the stencils of the nodes' positions, with zero multipliers
            let [fu, fv, fw] = &mut f;
            particles.spread_multiplier(&grid, &states, fu, fv, fw);
        }
        particles.enforce_rigid_motion(
            &grid,
            1e-3,
            &mut states,
            &mut Vec::new(),
            &mut u,
            &mut v,
            &mut w,
        );
        assert!(states[0].multiplier.iter().any(|f| norm(*f) > 1e-6));
        {
            let [fu, fv, fw] = &mut f;
            particles.spread_multiplier(&grid, &states, fu, fv, fw);
        }
        let mut rows: [Vec<usize>; 3] = Default::default();
        particles.spread_rows(&mut rows);
        for (c, (f, rows)) in f.iter().zip(&rows).enumerate() {
            assert!(
                rows.windows(2).all(|p| p[0] < p[1]),
                "{kernel}, component {c}: not sorted"
            );
            let written = (0..f.len() / grid.nx)
                .filter(|r| f[r * grid.nx..(r + 1) * grid.nx].iter().any(|&x| x != 0.0))
                .collect::<Vec<_>>();
            assert!(
                !written.is_empty(),
                "{kernel}, component {c}: nothing spread"
            );
            let missing: Vec<_> = written
                .iter()
                .filter(|r| rows.binary_search(r).is_err())
                .collect();
            assert!(
                missing.is_empty(),
                "{kernel}, component {c}: rows {missing:?} written, not named"
            );
            println!(
                "{kernel}, component {c}: {} rows named, {} written",
                rows.len(),
                written.len()
            );
        }
    }
}
