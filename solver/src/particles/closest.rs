//! Closest points between two spheroids: the iterative method of Lin & Han (2002) (SIAM J.
//! Optim. 13(1):298–308; solver.md §5.1), the geometry the paper's §2.2 uses for the collision
//! normal of a pair ("the connector of these two points").
//!
//! This file is only the geometry: no force, no history, no pair search. The DEM pair forces
//! and the contact stage that will call it belong to `contact.rs` (issue 15 §§1, 3).
//!
//! Each body is `E_i = {x : (x − c_i)ᵀ Q_i (x − c_i) ≤ 1}` with, for a spheroid of semi-axes
//! `a` (along the unit axis `p`), `b`, `b`: `Q = I/b² + (1/a² − 1/b²) p pᵀ` and
//! `M = Q⁻¹ = b² I + (a² − b²) p pᵀ`.
//!
//! **The iteration** ([`closest_points`]). Start from interior points `c̄1 ∈ E1`, `c̄2 ∈ E2`
//! (the centres, or a warm start, below). Then, repeatedly:
//!
//! 1. on the segment `x(t) = c̄1 + t (c̄2 − c̄1)`, `x^k` is where it leaves `E1` and `y^k`
//!    where it enters `E2` (one quadratic each, solved without cancellation). If the segment
//!    meets `E2` before it leaves `E1`, that part of the segment lies in both bodies: they
//!    overlap ([`Proximity::Overlap`], with a common point).
//! 2. `c̄1 ← x^k − γ1 ∇g1(x^k)`, `c̄2 ← y^k − γ2 ∇g2(y^k)` with `g_i(x) = (x − c_i)ᵀQ_i(x − c_i) − 1`
//!    and `γ_i = 1/λ_max(∇²g_i) = b_i²/2`: the centres of the largest balls with that
//!    step that lie inside `E_i` and touch it at `x^k`, `y^k`. Their radius is
//!    `b² |Q(x − c)|`, between `b²/a` (the curvature radius at a tip) and `b` (at the
//!    equator). Lin & Han prove that the distance between the balls decreases monotonically
//!    to the distance between the bodies.
//!
//! **Stopping rule: a certified bracket.** `|y^k − x^k|` is the distance of two surface
//! points, an upper bound. With `u = (y^k − x^k)/|y^k − x^k|`, the planes `u·x = u·c1 + h1(u)`
//! and `u·x = u·c2 − h2(u)` (`h_i(u) = √(uᵀ M_i u)`, the support function) enclose the two
//! bodies, so `u·(c2 − c1) − h1(u) − h2(u)` is a lower bound (and, when positive, a proof of
//! separation). The iteration stops when `upper − lower ≤ tol`; the distance reported is the
//! upper bound, so it is within `tol` of the true distance. At the solution the bracket is
//! second order in the error of the points, so the points and the normal are accurate to
//! about `√(tol · curvature radius)` and `√(tol / radius)`; this is what the tolerance buys.
//!
//! **Overlap.** The answer for intersecting bodies is [`Proximity::Overlap`] with a point
//! common to both (a certificate, found on the segment between the interior points), and *no
//! penetration depth*: the paper's contact (solver.md §5.3 pitfall 1) acts from a gap of
//! `d_c = h`, so an overlap should not happen, and its caller falls back as §5.3 pitfall 6
//! says. A pair touching within `tol` is reported as separated with a distance `≤ tol`.
//!
//! **Warm start.** [`Closest::warm`] holds the two witness points in their bodies' frames;
//! passed to the next call after the bodies moved, they are carried with the bodies, put back
//! on the surfaces and their inscribed-ball centres used as `c̄1`, `c̄2`. A warm start that is
//! not usable (not finite, zero) is ignored: the call then starts from the centres.
//!
//! Never a hang and never a panic: the input is checked ([`ClosestError::InvalidInput`]),
//! coincident interior points are a common point (an overlap), and the iteration count is
//! capped ([`ClosestError::NotConverged`]).

use super::Vec3;
use super::ellipsoid::Spheroid;
use super::quaternion::Quaternion;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// A spheroid placed in space: its shape, centre and orientation (the axis is
/// [`Quaternion::axis`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// Semi-axes.
    pub shape: Spheroid,
    /// Centre (space frame).
    pub centre: Vec3,
    /// Orientation (solver.md §6; body → space is `Aᵀ`).
    pub orientation: Quaternion,
}

/// Settings of [`closest_points`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestOptions {
    /// Most iterations before [`ClosestError::NotConverged`].
    pub max_iterations: usize,
    /// Width of the distance bracket at which the iteration stops, relative to the smaller
    /// semi-minor axis of the pair (plus a round-off floor of `8 ε` times the size of the
    /// configuration, so that a far-apart pair can converge).
    pub tolerance: f64,
}

impl Default for ClosestOptions {
    /// 1 000 iterations, a bracket of `1e-12 · min(b1, b2)`.
    fn default() -> Self {
        Self {
            max_iterations: 1000,
            tolerance: 1e-12,
        }
    }
}

/// The closest points of two separated spheroids.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closest {
    /// Distance between the surfaces: the upper bound of the bracket, `|points[1] − points[0]|`
    /// to round-off, within the tolerance of the true distance.
    pub distance: f64,
    /// A lower bound of the distance (a separating plane's gap; `> 0` proves separation).
    pub lower_bound: f64,
    /// The witness points on body 1 and body 2 (space frame).
    pub points: [Vec3; 2],
    /// Unit contact normal from body 1 to body 2, `(points[1] − points[0]) / distance`.
    pub normal: Vec3,
    /// Iterations taken (one per pair of projections).
    pub iterations: usize,
    /// The witness points in their bodies' frames, to warm-start the next call.
    pub warm: WarmStart,
}

/// Two body-frame points, one per body, from which [`closest_points`] starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmStart {
    /// Body-frame offsets from the centres of body 1 and body 2.
    pub body: [Vec3; 2],
}

/// What [`closest_points`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Proximity {
    /// The bodies are apart (or touch within the tolerance).
    Separated(Closest),
    /// The bodies intersect: `point` lies in both (no penetration depth is computed).
    Overlap {
        /// A point common to both bodies.
        point: Vec3,
        /// Iterations taken.
        iterations: usize,
    },
}

/// Why [`closest_points`] gave no answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClosestError {
    /// A centre, orientation, semi-axis or option is not finite or out of range.
    #[error("invalid input to the closest-point iteration: {0}")]
    InvalidInput(&'static str),
    /// The bracket did not close within the iteration cap.
    #[error(
        "closest points did not converge in {iterations} iterations: distance in [{lower}, {upper}], tolerance {tolerance}"
    )]
    NotConverged {
        /// Iterations taken (the cap).
        iterations: usize,
        /// The last lower bound.
        lower: f64,
        /// The last upper bound.
        upper: f64,
        /// The absolute tolerance the bracket had to reach.
        tolerance: f64,
    },
}

/// One body in the form the iteration uses.
#[derive(Debug, Clone, Copy)]
struct Body {
    c: Vector3<f64>,
    /// Body → space.
    rot: UnitQuaternion<f64>,
    p: Vector3<f64>,
    a: f64,
    b: f64,
    q: Matrix3<f64>,
    gamma: f64,
}

/// The crate's quaternion (scalar last, `Aᵀ` = its Hamilton rotation; quaternion.rs) as
/// nalgebra's body → space rotation; `None` if it is zero or not finite.
pub(crate) fn body_to_space(q: &Quaternion) -> Option<UnitQuaternion<f64>> {
    let [q1, q2, q3, q4] = q.q;
    let h = nalgebra::Quaternion::new(q4, q1, q2, q3);
    let n = h.norm();
    (n.is_finite() && n > 0.0).then(|| UnitQuaternion::new_unchecked(h / n))
}

impl Body {
    fn new(e: &Placed) -> Result<Self, ClosestError> {
        let Spheroid { a, b } = e.shape;
        if !(a.is_finite() && b.is_finite() && b > 0.0 && a >= b) {
            return Err(ClosestError::InvalidInput(
                "semi-axes must be finite with a >= b > 0",
            ));
        }
        let c = Vector3::from(e.centre);
        if !c.iter().all(|x| x.is_finite()) {
            return Err(ClosestError::InvalidInput("centre is not finite"));
        }
        let rot = body_to_space(&e.orientation).ok_or(ClosestError::InvalidInput(
            "orientation is zero or not finite",
        ))?;
        let p = rot * Vector3::x();
        let q = Matrix3::identity() / (b * b) + p * p.transpose() * (1.0 / (a * a) - 1.0 / (b * b));
        Ok(Self {
            c,
            rot,
            p,
            a,
            b,
            q,
            gamma: 0.5 * b * b,
        })
    }

    /// Support function `h(u) = max_{x∈E} u·(x − c) = √(b² + (a² − b²)(p·u)²)` for unit `u`.
    fn support(&self, u: &Vector3<f64>) -> f64 {
        let pu = self.p.dot(u);
        (self.b * self.b + (self.a * self.a - self.b * self.b) * pu * pu).sqrt()
    }

    /// `t ≥ 0` where `x0 + t d` leaves the body, for an interior `x0` and `d ≠ 0`: the positive
    /// root of `(dᵀQd) t² + 2 dᵀQ(x0 − c) t + (x0 − c)ᵀQ(x0 − c) − 1 = 0`, without
    /// cancellation.
    fn exit(&self, x0: &Vector3<f64>, d: &Vector3<f64>) -> f64 {
        let r = x0 - self.c;
        let qd = self.q * d;
        let a = d.dot(&qd);
        let b = r.dot(&qd);
        let c = r.dot(&(self.q * r)) - 1.0;
        if c >= 0.0 {
            // On the surface to round-off (interior points never are by construction).
            return 0.0;
        }
        let s = (b * b - a * c).sqrt();
        if b <= 0.0 { (s - b) / a } else { -c / (b + s) }
    }

    /// The centre of the inscribed ball tangent at the surface point `x`: `x − γ ∇g(x)`.
    fn ball_centre(&self, x: &Vector3<f64>) -> Vector3<f64> {
        x - self.q * (x - self.c) * (2.0 * self.gamma)
    }

    /// A body-frame point carried to space and put back on the surface along its ray from the
    /// centre; `None` if it is zero or not finite.
    fn surface_from_body(&self, s: Vec3) -> Option<Vector3<f64>> {
        let s = Vector3::from(s);
        let g = (s.x / self.a).powi(2) + (s.y / self.b).powi(2) + (s.z / self.b).powi(2);
        let k = g.sqrt();
        (k.is_finite() && k > 0.0).then(|| self.c + self.rot * (s / k))
    }

    fn body_frame(&self, x: &Vector3<f64>) -> Vec3 {
        (self.rot.inverse() * (x - self.c)).into()
    }
}

/// The closest points of two spheroids by Lin & Han's iteration (module docs), cold from the
/// centres or warm from `warm` (a previous [`Closest::warm`] for the same pair, same order).
pub fn closest_points(
    e1: &Placed,
    e2: &Placed,
    warm: Option<&WarmStart>,
    options: &ClosestOptions,
) -> Result<Proximity, ClosestError> {
    if !(options.tolerance.is_finite() && options.tolerance >= 0.0) {
        return Err(ClosestError::InvalidInput(
            "tolerance must be finite and not negative",
        ));
    }
    let b1 = Body::new(e1)?;
    let b2 = Body::new(e2)?;
    let size = (b2.c - b1.c).norm() + b1.a + b2.a;
    let tol = options.tolerance * b1.b.min(b2.b) + 8.0 * f64::EPSILON * size;

    // Interior starting points: the centres, or the inscribed-ball centres at the warm points.
    let warm_points = warm.and_then(|w| {
        Some((
            b1.surface_from_body(w.body[0])?,
            b2.surface_from_body(w.body[1])?,
        ))
    });
    let (mut c1, mut c2) = match warm_points {
        Some((x, y)) => (b1.ball_centre(&x), b2.ball_centre(&y)),
        None => (b1.c, b2.c),
    };

    let (mut lower, mut upper) = (f64::NEG_INFINITY, f64::INFINITY);
    for k in 1..=options.max_iterations {
        let d = c2 - c1;
        if d == Vector3::zeros() {
            // The interior points coincide: a common point.
            return Ok(Proximity::Overlap {
                point: c1.into(),
                iterations: k,
            });
        }
        let t1 = b1.exit(&c1, &d);
        let s2 = b2.exit(&c2, &(-d));
        let gap = 1.0 - t1 - s2;
        if gap <= 0.0 {
            // The segment is in E1 on [0, t1] and in E2 on [1 − s2, 1]: these meet.
            let t = 0.5 * ((1.0 - s2).max(0.0) + t1.min(1.0));
            return Ok(Proximity::Overlap {
                point: (c1 + d * t).into(),
                iterations: k,
            });
        }
        let x = c1 + d * t1;
        let y = c2 - d * s2;
        let diff = d * gap;
        upper = diff.norm();
        let u = diff / upper;
        lower = u.dot(&(b2.c - b1.c)) - b1.support(&u) - b2.support(&u);
        if upper - lower <= tol {
            return Ok(Proximity::Separated(Closest {
                distance: upper,
                lower_bound: lower,
                points: [x.into(), y.into()],
                normal: u.into(),
                iterations: k,
                warm: WarmStart {
                    body: [b1.body_frame(&x), b2.body_frame(&y)],
                },
            }));
        }
        if !(upper.is_finite() && lower.is_finite()) {
            // Cannot happen for valid input; refuse rather than iterate on NaN.
            return Err(ClosestError::InvalidInput(
                "the iteration produced a non-finite point",
            ));
        }
        c1 = b1.ball_centre(&x);
        c2 = b2.ball_centre(&y);
    }
    Err(ClosestError::NotConverged {
        iterations: options.max_iterations,
        lower,
        upper,
        tolerance: tol,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::noise;

    /// Uniform numbers from the crate's xorshift ([`noise`]), drawn in order.
    struct Draws {
        v: Vec<f64>,
        i: usize,
    }

    impl Draws {
        fn new(seed: u64) -> Self {
            Self {
                v: noise(1 << 16, seed, 1.0),
                i: 0,
            }
        }
        /// In `[0, 1)`.
        fn unit(&mut self) -> f64 {
            if self.i == self.v.len() {
                let seed = self.v[0].to_bits() ^ self.v[self.i - 1].to_bits();
                self.v = noise(1 << 16, seed, 1.0);
                self.i = 0;
            }
            self.i += 1;
            0.5 * (self.v[self.i - 1] + 1.0)
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.unit()
        }
        fn log_range(&mut self, lo: f64, hi: f64) -> f64 {
            (lo.ln() + (hi.ln() - lo.ln()) * self.unit()).exp()
        }
        /// A unit vector, uniform on the sphere.
        fn direction(&mut self) -> Vec3 {
            let z = self.range(-1.0, 1.0);
            let phi = self.range(0.0, 2.0 * std::f64::consts::PI);
            let r = (1.0 - z * z).sqrt();
            [r * phi.cos(), r * phi.sin(), z]
        }
        /// A rotation, uniform on SO(3) (a uniform unit quaternion, Shoemake).
        fn orientation(&mut self) -> Quaternion {
            let (u1, u2, u3) = (self.unit(), self.unit(), self.unit());
            let tau = 2.0 * std::f64::consts::PI;
            let (s, t) = ((1.0 - u1).sqrt(), u1.sqrt());
            Quaternion::normalized([
                s * (tau * u2).sin(),
                s * (tau * u2).cos(),
                t * (tau * u3).sin(),
                t * (tau * u3).cos(),
            ])
            .unwrap()
        }
    }

    fn v(x: Vec3) -> Vector3<f64> {
        Vector3::from(x)
    }

    /// The paper's spheroid: a = H/6, b = H/24.
    const PAPER: Spheroid = Spheroid {
        a: 1.0 / 6.0,
        b: 1.0 / 24.0,
    };

    /// The body-frame surface point on the ray `dir` and the body-frame outward normal there.
    fn surface_body(shape: &Spheroid, dir: Vec3) -> (Vector3<f64>, Vector3<f64>) {
        let d = v(dir);
        let (a2, b2) = (shape.a * shape.a, shape.b * shape.b);
        let s = d / (d.x * d.x / a2 + (d.y * d.y + d.z * d.z) / b2).sqrt();
        let n = Vector3::new(s.x / a2, s.y / b2, s.z / b2).normalize();
        (s, n)
    }

    /// A pair whose distance is known exactly: the point `x1` of body 1 on the ray `dir` (body
    /// frame), outward unit normal `n`, and body 2 placed so that its support point along `−n`
    /// is `x1 + gap n`. Both supporting planes are normal to `n`, so these are the closest
    /// points and the distance is `gap` (a negative `gap` gives an overlap of depth `−gap` along
    /// `n`). Returns the pair and the two points.
    #[allow(clippy::type_complexity)]
    fn pair_with_gap(
        s1: Spheroid,
        q1: Quaternion,
        c1: Vec3,
        dir: Vec3,
        s2: Spheroid,
        q2: Quaternion,
        gap: f64,
    ) -> (Placed, Placed, [Vector3<f64>; 2]) {
        let (sb, nb) = surface_body(&s1, dir);
        let x1 = v(c1) + v(q1.to_space(sb.into()));
        let n = v(q1.to_space(nb.into())).normalize();
        let p2 = v(q2.axis());
        let m2 =
            Matrix3::identity() * (s2.b * s2.b) + p2 * p2.transpose() * (s2.a * s2.a - s2.b * s2.b);
        let h2 = (n.dot(&(m2 * n))).sqrt();
        let y = x1 + n * gap;
        let c2 = y + m2 * n / h2;
        (
            Placed {
                shape: s1,
                centre: c1,
                orientation: q1,
            },
            Placed {
                shape: s2,
                centre: c2.into(),
                orientation: q2,
            },
            [x1, y],
        )
    }

    /// Distance from the point `(z, r)`, `z, r ≥ 0`, to the ellipse `(z/e0)² + (r/e1)² = 1`,
    /// `e0 ≥ e1`, for a point outside it (Eberly's robust bisection, "Distance from a point to
    /// an ellipse, an ellipsoid, or a hyperellipsoid").
    fn ellipse_distance(e0: f64, e1: f64, y0: f64, y1: f64) -> f64 {
        if y1 > 0.0 {
            if y0 > 0.0 {
                let (z0, z1) = (y0 / e0, y1 / e1);
                let g = z0 * z0 + z1 * z1 - 1.0;
                if g == 0.0 {
                    return 0.0;
                }
                let r0 = (e0 / e1).powi(2);
                let n0 = r0 * z0;
                let (mut s0, mut s1) = (z1 - 1.0, if g < 0.0 { 0.0 } else { n0.hypot(z1) - 1.0 });
                let mut s = 0.0;
                for _ in 0..2000 {
                    s = 0.5 * (s0 + s1);
                    if s == s0 || s == s1 {
                        break;
                    }
                    let (ra, rb) = (n0 / (s + r0), z1 / (s + 1.0));
                    let gs = ra * ra + rb * rb - 1.0;
                    if gs > 0.0 {
                        s0 = s;
                    } else if gs < 0.0 {
                        s1 = s;
                    } else {
                        break;
                    }
                }
                let x0 = r0 * y0 / (s + r0);
                let x1 = y1 / (s + 1.0);
                (x0 - y0).hypot(x1 - y1)
            } else {
                (y1 - e1).abs()
            }
        } else {
            let (numer, denom) = (e0 * y0, e0 * e0 - e1 * e1);
            if numer < denom {
                let xd = numer / denom;
                let (x0, x1) = (e0 * xd, e1 * (1.0 - xd * xd).max(0.0).sqrt());
                (x0 - y0).hypot(x1)
            } else {
                (y0 - e0).abs()
            }
        }
    }

    /// Distance from the space point `x` (outside) to the spheroid `e`: in the plane of its
    /// axis and the point, an ellipse distance.
    fn point_distance(e: &Placed, x: Vector3<f64>) -> f64 {
        let s = e.orientation.to_body((x - v(e.centre)).into());
        ellipse_distance(e.shape.a, e.shape.b, s[0].abs(), s[1].hypot(s[2]))
    }

    /// Minimises `f` over `(u, w)` by Nelder–Mead from `x0` with initial step `h`, until the
    /// simplex is smaller than `tol`.
    fn nelder_mead(f: impl Fn(f64, f64) -> f64, x0: [f64; 2], h: f64, tol: f64) -> f64 {
        let mut s = [x0, [x0[0] + h, x0[1]], [x0[0], x0[1] + h]];
        let mut fs = s.map(|p| f(p[0], p[1]));
        for _ in 0..5000 {
            let mut idx = [0, 1, 2];
            idx.sort_by(|&i, &j| fs[i].total_cmp(&fs[j]));
            s = idx.map(|i| s[i]);
            fs = idx.map(|i| fs[i]);
            let size = (0..2)
                .map(|k| (s[1][k] - s[0][k]).abs().max((s[2][k] - s[0][k]).abs()))
                .fold(0.0, f64::max);
            if size < tol {
                break;
            }
            let m = [0.5 * (s[0][0] + s[1][0]), 0.5 * (s[0][1] + s[1][1])];
            let at = |t: f64| [m[0] + t * (s[2][0] - m[0]), m[1] + t * (s[2][1] - m[1])];
            let r = at(-1.0);
            let fr = f(r[0], r[1]);
            if fr < fs[0] {
                let e = at(-2.0);
                let fe = f(e[0], e[1]);
                (s[2], fs[2]) = if fe < fr { (e, fe) } else { (r, fr) };
            } else if fr < fs[1] {
                (s[2], fs[2]) = (r, fr);
            } else {
                let c = if fr < fs[2] { at(-0.5) } else { at(0.5) };
                let fc = f(c[0], c[1]);
                if fc < fs[2].min(fr) {
                    (s[2], fs[2]) = (c, fc);
                } else {
                    for i in 1..3 {
                        s[i] = [0.5 * (s[0][0] + s[i][0]), 0.5 * (s[0][1] + s[i][1])];
                        fs[i] = f(s[i][0], s[i][1]);
                    }
                }
            }
        }
        fs.into_iter().fold(f64::INFINITY, f64::min)
    }

    /// The reference distance of a separated pair, independent of Lin & Han: the distance to
    /// body 2 of points of body 1's surface, on a parametric grid of `nt × np` points
    /// (`(a cos θ, b sin θ cos φ, b sin θ sin φ)`), then minimised by Nelder–Mead over the
    /// tangent plane at the best grid point (points put back on the surface along their ray),
    /// restarted once.
    fn reference_distance(e1: &Placed, e2: &Placed, nt: usize, np: usize) -> f64 {
        let Spheroid { a, b } = e1.shape;
        let on_1 = |s: Vector3<f64>| {
            let k = ((s.x / a).powi(2) + (s.y / b).powi(2) + (s.z / b).powi(2)).sqrt();
            v(e1.centre) + v(e1.orientation.to_space((s / k).into()))
        };
        let (mut best, mut best_s) = (f64::INFINITY, Vector3::zeros());
        for i in 0..nt {
            let th = std::f64::consts::PI * (i as f64 + 0.5) / nt as f64;
            for j in 0..np {
                let ph = 2.0 * std::f64::consts::PI * j as f64 / np as f64;
                let s = Vector3::new(
                    a * th.cos(),
                    b * th.sin() * ph.cos(),
                    b * th.sin() * ph.sin(),
                );
                let d = point_distance(e2, on_1(s));
                if d < best {
                    (best, best_s) = (d, s);
                }
            }
        }
        let (_, n) = surface_body(&e1.shape, best_s.into());
        let t1 = n
            .cross(&Vector3::x())
            .try_normalize(1e-6)
            .unwrap_or_else(|| n.cross(&Vector3::y()).normalize());
        let t2 = n.cross(&t1);
        let f = |u: f64, w: f64| point_distance(e2, on_1(best_s + t1 * u + t2 * w));
        let h =
            (std::f64::consts::PI * a / nt as f64).max(2.0 * std::f64::consts::PI * b / np as f64);
        let first = nelder_mead(f, [0.0, 0.0], h, 1e-13 * a);
        best.min(first)
            .min(nelder_mead(f, [0.0, 0.0], 1e-3 * h, 1e-14 * a))
    }

    fn separated(r: Result<Proximity, ClosestError>) -> Closest {
        match r {
            Ok(Proximity::Separated(c)) => c,
            other => panic!("expected separated bodies, got {other:?}"),
        }
    }

    /// The 1 000 random pairs: a third generic (paper shape or random aspect ratios up to 6,
    /// gaps 1e-3 b … 2a), a third near-touching (gaps 1e-7 b … 1e-2 b), a third nearly
    /// parallel (equal shapes, axes 1e-6 … 1e-2 rad apart, contacts near the equator for
    /// half of them, gaps 1e-6 b … a).
    #[allow(clippy::type_complexity)]
    fn random_pairs(
        n: usize,
        seed: u64,
    ) -> Vec<(&'static str, Placed, Placed, f64, [Vector3<f64>; 2])> {
        let mut r = Draws::new(seed);
        (0..n)
            .map(|i| {
                let kind = ["generic", "near-touching", "nearly parallel"][i % 3];
                let shape = |r: &mut Draws| {
                    if r.unit() < 0.5 {
                        PAPER
                    } else {
                        let b = r.range(0.02, 0.06);
                        Spheroid::new(b * r.range(1.0, 6.0), b).unwrap()
                    }
                };
                let s1 = shape(&mut r);
                let q1 = r.orientation();
                let c1 = [r.range(-1.0, 1.0), r.range(-0.5, 0.5), r.range(-1.0, 1.0)];
                let mut dir = r.direction();
                let (s2, q2, gap) = match kind {
                    "generic" => {
                        let s2 = shape(&mut r);
                        (s2, r.orientation(), r.log_range(1e-3 * s1.b, 2.0 * s1.a))
                    }
                    "near-touching" => {
                        let s2 = shape(&mut r);
                        (s2, r.orientation(), r.log_range(1e-7 * s1.b, 1e-2 * s1.b))
                    }
                    _ => {
                        if r.unit() < 0.5 {
                            let phi = r.range(0.0, 2.0 * std::f64::consts::PI);
                            dir = [r.range(-0.05, 0.05), phi.cos(), phi.sin()];
                        }
                        let axis = r.direction();
                        let angle = r.log_range(1e-6, 1e-2);
                        let q2 = q1.rotated_space(axis, angle);
                        (s1, q2, r.log_range(1e-6 * s1.b, s1.a))
                    }
                };
                let (e1, e2, pts) = pair_with_gap(s1, q1, c1, dir, s2, q2, gap);
                (kind, e1, e2, gap, pts)
            })
            .collect()
    }

    /// Mean and max of iteration counts.
    fn mean_max(it: &[usize]) -> (f64, usize) {
        let mean = it.iter().sum::<usize>() as f64 / it.len() as f64;
        (mean, it.iter().copied().max().unwrap_or(0))
    }

    /// The acceptance test of issue 15 §2: on 1 000 random pairs (generic, near-touching with
    /// gaps down to 1e-7 b, nearly parallel), the distance is within 1e-6 a of the sampled
    /// reference. The reference is itself checked against the constructed exact distance, and
    /// the points against the constructed ones.
    #[test]
    fn distance_matches_surface_sampling_on_1000_random_pairs() {
        let opts = ClosestOptions::default();
        let (mut err_ref, mut err_exact, mut ref_exact, mut point_err) =
            (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let mut iterations = std::collections::BTreeMap::<&str, Vec<usize>>::new();
        for (kind, e1, e2, gap, pts) in random_pairs(1000, 15) {
            let c = separated(closest_points(&e1, &e2, None, &opts));
            let a = e1.shape.a;
            let reference = reference_distance(&e1, &e2, 32, 48);
            assert!(
                (c.distance - reference).abs() <= 1e-6 * a,
                "{kind}: {} vs sampled {reference} (exact {gap})",
                c.distance
            );
            err_ref = err_ref.max((c.distance - reference).abs() / a);
            err_exact = err_exact.max((c.distance - gap).abs() / a);
            ref_exact = ref_exact.max((reference - gap).abs() / a);
            // The reference is exact to far better than the 1e-6 a it is used for.
            assert!(
                (reference - gap).abs() <= 1e-9 * a,
                "{kind}: sampled {reference}, exact {gap}"
            );
            // The bracket holds the exact distance.
            assert!(
                c.lower_bound <= gap + 1e-14 && gap <= c.distance + 1e-14,
                "{kind}: {c:?}, {gap}"
            );
            assert!(c.lower_bound > 0.0, "{kind}: separation not proved: {c:?}");
            // On the surfaces, the normal and the points those of the construction.
            for (e, x) in [(&e1, c.points[0]), (&e2, c.points[1])] {
                let s = e.orientation.to_body((v(x) - v(e.centre)).into());
                let g =
                    (s[0] / e.shape.a).powi(2) + (s[1].powi(2) + s[2].powi(2)) / e.shape.b.powi(2);
                assert!(
                    (g - 1.0).abs() < 1e-12,
                    "{kind}: off the surface by {}",
                    g - 1.0
                );
            }
            let n = (pts[1] - pts[0]) / gap;
            assert!(
                (v(c.normal) - n).norm() < 1e-5,
                "{kind}: normal {:?} vs {n}",
                c.normal
            );
            let pe = (v(c.points[0]) - pts[0])
                .norm()
                .max((v(c.points[1]) - pts[1]).norm())
                / a;
            assert!(pe < 1e-5, "{kind}: points off by {pe} a");
            point_err = point_err.max(pe);
            iterations.entry(kind).or_default().push(c.iterations);
        }
        eprintln!(
            "1000 pairs: max |d − sampled| = {err_ref:.2e} a, max |d − exact| = {err_exact:.2e} a, \
             max |sampled − exact| = {ref_exact:.2e} a, max point error {point_err:.2e} a"
        );
        for (kind, it) in &iterations {
            let (mean, max) = mean_max(it);
            eprintln!("  {kind}: iterations mean {mean:.1}, max {max}");
            assert!(max < opts.max_iterations);
        }
    }

    /// The sphere limit `a = b`: the first segment joins the centres, the normals are aligned
    /// at once, and the distance is `|c1 − c2| − r1 − r2`.
    #[test]
    fn sphere_limit_is_exact() {
        let mut r = Draws::new(7);
        for _ in 0..500 {
            let (r1, r2) = (r.range(0.01, 0.3), r.range(0.01, 0.3));
            let c1 = [r.range(-1.0, 1.0), r.range(-1.0, 1.0), r.range(-1.0, 1.0)];
            let dir = v(r.direction());
            let gap = r.log_range(1e-9, 1.0);
            let c2 = v(c1) + dir * (r1 + r2 + gap);
            let e1 = Placed {
                shape: Spheroid::new(r1, r1).unwrap(),
                centre: c1,
                orientation: r.orientation(),
            };
            let e2 = Placed {
                shape: Spheroid::new(r2, r2).unwrap(),
                centre: c2.into(),
                orientation: r.orientation(),
            };
            let c = separated(closest_points(&e1, &e2, None, &ClosestOptions::default()));
            let want = (c2 - v(c1)).norm() - r1 - r2;
            assert!(
                (c.distance - want).abs() <= 1e-12,
                "{} vs {want}",
                c.distance
            );
            assert_eq!(c.iterations, 1);
            let n = (c2 - v(c1)).normalize();
            assert!((v(c.points[0]) - (v(c1) + n * r1)).norm() <= 1e-12);
            assert!((v(c.points[1]) - (c2 - n * r2)).norm() <= 1e-12);
        }
    }

    /// Swapping the bodies gives the same distance and the points swapped.
    #[test]
    fn symmetric_in_the_pair() {
        let opts = ClosestOptions::default();
        let (mut dd, mut dp) = (0.0f64, 0.0f64);
        for (kind, e1, e2, _, _) in random_pairs(600, 16) {
            let c12 = separated(closest_points(&e1, &e2, None, &opts));
            let c21 = separated(closest_points(&e2, &e1, None, &opts));
            let a = e1.shape.a.max(e2.shape.a);
            let tol = opts.tolerance * e1.shape.b.min(e2.shape.b);
            assert!(
                (c12.distance - c21.distance).abs() <= 2.0 * tol + 1e-15,
                "{kind}"
            );
            let p = (v(c12.points[0]) - v(c21.points[1]))
                .norm()
                .max((v(c12.points[1]) - v(c21.points[0])).norm());
            assert!(p <= 1e-5 * a, "{kind}: points {p}");
            assert!((v(c12.normal) + v(c21.normal)).norm() < 1e-5, "{kind}");
            dd = dd.max((c12.distance - c21.distance).abs() / a);
            dp = dp.max(p / a);
        }
        eprintln!("swapped: max |d12 − d21| = {dd:.2e} a, max point difference {dp:.2e} a");
    }

    /// A cap too small for the pair is a typed error carrying the bracket, not a hang.
    #[test]
    fn iteration_cap_is_a_clear_error() {
        let (e1, e2, _) = pair_with_gap(
            PAPER,
            Quaternion::IDENTITY,
            [0.0; 3],
            [1.0, 0.3, 0.2],
            PAPER,
            Quaternion::from_axis([0.3, 1.0, -0.4]).unwrap(),
            1e-3,
        );
        let full = separated(closest_points(&e1, &e2, None, &ClosestOptions::default()));
        assert!(full.iterations > 3, "{}", full.iterations);
        for cap in [0, 1, 3] {
            let opts = ClosestOptions {
                max_iterations: cap,
                ..ClosestOptions::default()
            };
            match closest_points(&e1, &e2, None, &opts) {
                Err(
                    e @ ClosestError::NotConverged {
                        iterations,
                        lower,
                        upper,
                        ..
                    },
                ) => {
                    assert_eq!(iterations, cap);
                    assert!(lower < upper);
                    assert!(e.to_string().contains("did not converge"), "{e}");
                }
                other => panic!("cap {cap}: {other:?}"),
            }
        }
    }

    /// Overlapping pairs (depth 1e-6 b … b) are reported as such, with a point in both.
    #[test]
    fn overlap_is_reported_with_a_common_point() {
        let mut r = Draws::new(21);
        let mut it = Vec::new();
        for _ in 0..300 {
            let (q1, q2) = (r.orientation(), r.orientation());
            let depth = r.log_range(1e-6, 1.0) * PAPER.b;
            let (e1, e2, _) =
                pair_with_gap(PAPER, q1, [0.1, 0.2, 0.3], r.direction(), PAPER, q2, -depth);
            match closest_points(&e1, &e2, None, &ClosestOptions::default()) {
                Ok(Proximity::Overlap { point, iterations }) => {
                    for e in [&e1, &e2] {
                        let s = e.orientation.to_body((v(point) - v(e.centre)).into());
                        let g = (s[0] / e.shape.a).powi(2)
                            + (s[1].powi(2) + s[2].powi(2)) / e.shape.b.powi(2);
                        assert!(g <= 1.0 + 1e-12, "{point:?} not in {e:?}: {g}");
                    }
                    it.push(iterations);
                }
                other => panic!("depth {depth}: {other:?}"),
            }
        }
        let (mean, max) = mean_max(&it);
        eprintln!("overlap found in mean {mean:.1}, max {max} iterations");
    }

    /// Coincident centres, identical bodies and non-finite input: an answer or a typed error.
    #[test]
    fn degenerate_input_is_an_answer_or_an_error() {
        let opts = ClosestOptions::default();
        let e = Placed {
            shape: PAPER,
            centre: [0.1, 0.2, 0.3],
            orientation: Quaternion::from_axis([1.0, 2.0, 3.0]).unwrap(),
        };
        let turned = Placed {
            orientation: Quaternion::from_axis([0.0, 1.0, 0.0]).unwrap(),
            ..e
        };
        for (x, y) in [(e, e), (e, turned)] {
            assert!(matches!(
                closest_points(&x, &y, None, &opts),
                Ok(Proximity::Overlap { .. })
            ));
        }
        let bad = |f: &dyn Fn(&mut Placed)| {
            let mut b = e;
            f(&mut b);
            b
        };
        for b in [
            bad(&|b| b.centre[1] = f64::NAN),
            bad(&|b| b.centre[0] = f64::INFINITY),
            bad(&|b| b.orientation.q = [0.0; 4]),
            bad(&|b| b.orientation.q[2] = f64::NAN),
            bad(&|b| b.shape.b = 0.0),
            bad(&|b| b.shape.a = 0.5 * b.shape.b),
            bad(&|b| b.shape.a = f64::NAN),
        ] {
            for (x, y) in [(&e, &b), (&b, &e)] {
                assert!(
                    matches!(
                        closest_points(x, y, None, &opts),
                        Err(ClosestError::InvalidInput(_))
                    ),
                    "{b:?}"
                );
            }
        }
        let far = Placed {
            centre: [1.0, 0.2, 0.3],
            ..turned
        };
        let nan_tol = ClosestOptions {
            tolerance: f64::NAN,
            ..opts
        };
        assert!(matches!(
            closest_points(&e, &far, None, &nan_tol),
            Err(ClosestError::InvalidInput(_))
        ));
        // An unusable warm start is ignored.
        let cold = closest_points(&e, &far, None, &opts).unwrap();
        for w in [
            [[0.0; 3], [0.0; 3]],
            [[f64::NAN; 3], [1.0; 3]],
            [[1.0; 3], [f64::INFINITY; 3]],
        ] {
            assert_eq!(
                closest_points(&e, &far, Some(&WarmStart { body: w }), &opts).unwrap(),
                cold
            );
        }
    }

    /// nalgebra's rotation of the crate's quaternion is `Aᵀ` (body → space).
    #[test]
    fn body_to_space_is_a_transpose() {
        let mut r = Draws::new(3);
        for _ in 0..50 {
            let q = r.orientation();
            let x = r.direction();
            let got = body_to_space(&q).unwrap() * v(x);
            assert!((got - v(q.to_space(x))).norm() < 1e-15);
        }
    }

    /// Iterations cold and warm (from the answer before the motion) after each body moved by
    /// `shift · b` and turned by `angle`, on the random pairs with gaps above `0.2 b`.
    fn warm_and_cold(shift: f64, angle: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let opts = ClosestOptions::default();
        let mut r = Draws::new(seed);
        let (mut cold, mut warm) = (Vec::new(), Vec::new());
        for (_, e1, e2, gap, _) in random_pairs(600, seed) {
            if gap < 0.2 * e1.shape.b.max(e2.shape.b) {
                continue;
            }
            let first = separated(closest_points(&e1, &e2, None, &opts));
            let mut moved = [e1, e2];
            for e in &mut moved {
                let dx = v(r.direction()) * (shift * e.shape.b);
                e.centre = (v(e.centre) + dx).into();
                e.orientation = e.orientation.rotated_space(r.direction(), angle);
            }
            let c = separated(closest_points(&moved[0], &moved[1], None, &opts));
            let w = separated(closest_points(
                &moved[0],
                &moved[1],
                Some(&first.warm),
                &opts,
            ));
            let tol = opts.tolerance * e1.shape.b.min(e2.shape.b);
            assert!((c.distance - w.distance).abs() <= 2.0 * tol + 1e-15);
            cold.push(c.iterations);
            warm.push(w.iterations);
        }
        (cold, warm)
    }

    /// After a small motion, the previous answer's points take fewer iterations than the
    /// centres, to the same distance: a DEM sub-step (1e-3 b, 1e-4 rad) and a flow step
    /// (1e-2 b, 1e-2 rad).
    #[test]
    fn warm_start_converges_in_fewer_iterations() {
        for (name, shift, angle) in [("sub-step", 1e-3, 1e-4), ("flow step", 1e-2, 1e-2)] {
            let (cold, warm) = warm_and_cold(shift, angle, 17);
            let ((mc, xc), (mw, xw)) = (mean_max(&cold), mean_max(&warm));
            let worse = cold.iter().zip(&warm).filter(|(c, w)| w > c).count();
            eprintln!(
                "{name}, {} pairs: cold mean {mc:.1} max {xc}, warm mean {mw:.1} max {xw}, \
                 warm slower on {worse}",
                cold.len()
            );
            assert!(cold.len() > 100);
            assert!(mw < mc, "warm {mw} vs cold {mc}");
        }
    }
}
