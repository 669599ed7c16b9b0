//! Rigid prolate spheroids for the direct-forcing fictitious-domain (DF/FD) method of
//! Yu & Shao (2007) as the paper uses it (solver.md §§2, 5.2, 6): the pure building blocks of
//! the particle stages, and [`coupling`] and [`contact`], the stages [`crate::Model`] runs with
//! them.
//!
//! * [`quaternion`]: orientation with the corrected convention of solver.md §6 and a
//!   second-order integrator.
//! * [`ellipsoid`]: spheroid geometry and inertia, the body-frame node lattice of §2.4, the
//!   closed-form wall gap of §5.2.
//! * [`transfer`]: interpolation and spreading on the staggered lattices (§2.5) with the
//!   paper's trilinear kernel or a smoother one ([`Kernel`]: Roma–Peskin–Berger three-point,
//!   Peskin four-point).
//! * [`closest`]: closest points between two spheroids (Lin & Han 2002, solver.md §5.1), with a
//!   warm start and a certified distance bracket.
//! * [`rigid`]: the rigid-body sub-problem and the new multiplier (§2.3 steps 4–5, paper
//!   eqs. 9–11).
//! * [`placement`]: seeded random placement without overlap (`[random_particles]`).
//! * [`pairs`]: the pair search (a cell list, periodic images in x and z) and the contact
//!   history of each pair.
//! * [`contact`]: the DEM contact of the free particles with the walls and with each other
//!   (§5.3–5.4), the stage between the rigid-body projection (and pair search) and the
//!   correction.
//!
//! Vectors are plain `[f64; 3]`, matrices row-major `[[f64; 3]; 3]` (`closest` computes with
//! nalgebra inside and speaks these types at its boundary).

pub mod closest;
pub mod contact;
pub mod coupling;
pub mod ellipsoid;
mod linalg;
pub mod pairs;
pub mod placement;
pub mod quaternion;
pub mod rigid;
pub mod transfer;

/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A 3×3 matrix, row-major (`m[row][col]`).
pub type Mat3 = [[f64; 3]; 3];

pub use closest::{
    Closest, ClosestError, ClosestOptions, Placed, Proximity, WarmStart, closest_points,
};
pub use contact::WallContact;
pub use coupling::{Motion, ParticleSample, ParticleSpec, ParticleState, Particles};
pub use ellipsoid::{GeometryError, NodeSet, Spheroid, WallGaps};
pub use pairs::{PairKey, PairState};
pub use placement::{MAX_ATTEMPTS, PlacedParticle, PlacementError, RandomPlacement, place_random};
pub use quaternion::Quaternion;
pub use rigid::{Impulse, RigidBody, RigidError, RigidMotion, update_multiplier};
pub use transfer::{Component, Kernel, Stencil, StencilView, Stencils};
