//! The checkpoint state of a [`Model`] and its binary codec.
//!
//! A checkpoint holds the [`State`], exactly: velocity, pressure `pⁿ⁻½`, the polymer's
//! prognostic field (`C = B − I`, or `Ψ = log B` in the log formulation, from which `C` is
//! recovered on restore by the same pointwise function the step uses, so bit for bit), the AB2
//! history `Gⁿ⁻¹`, the step count, and each particle's centre, quaternion, `U`, `ω`, the `Uⁿ`,
//! `ωⁿ` of the last step ([`ParticleState::previous`]), multipliers and the tangential springs
//! of its wall contacts, and the history of each candidate pair ([`PairState`]: tangential
//! spring, last normal, Lin–Han warm start). There is no other carried state: the springs and
//! the pair histories are the only DEM contact history, nothing is random, and the workspace
//! (FFT plans, buffers, stencils, the spread forcing, the motion between the rigid-body stages,
//! the pair search's candidates) is overwritten before it is read in every step, so it is
//! rebuilt on restore, never stored.
//!
//! The codec is plain little-endian (`f64` as its IEEE-754 bits, so every value round-trips
//! exactly), versioned by [`STATE_CODEC_VERSION`] (versions 2, without the pair section, and
//! 3, without the formulation byte, are still read: [`OLDEST_STATE_CODEC_VERSION`]):
//!
//! ```text
//! u32 codec version | u64 step | u64 nx, ny, nz | u64 particles
//! f64 array u, v, w, p            (each: u64 length, then the values, plane by plane without
//!                                  the padding of the memory layout, `Grid::stride`)
//! u8 has a polymer, [u8 formulation (0: C = B − I follows, 1: Ψ = log B), f64 array]
//! u8 has G^{n-1}, [3 f64 arrays]
//! per particle: position (3), quaternion (4), U (3), ω (3), Uⁿ (3), ωⁿ (3), bottom- and
//!               top-wall tangential springs (3 + 3), f64 array of the multipliers (3 per node)
//! u64 pairs
//! per pair:     u64 i, u64 j, i64 image x, i64 image z, spring (3), normal (3), warm-start
//!               points in the frames of i and j (3 + 3)
//! ```
//!
//! The solver does no I/O of its own: [`Model::encode_state`] writes into any [`Write`] the
//! caller hands it, and [`Model::restore`] reads from bytes. Framing, checksums and files are
//! the runner's.

use std::io::{self, Write};

use crate::conformation::ConfLayout;
use crate::error::ConfigError;
use crate::grid::Grid;
use crate::model::{Model, Scene, State};
use crate::params::{Formulation, ModelConfig};
use crate::particles::{PairKey, PairState, ParticleState, Quaternion, RigidMotion};

/// Version of the state codec; bumped whenever the layout above changes (2: the wall
/// contacts' tangential springs; 3: the pair histories; 4: the formulation byte before the
/// polymer's field).
pub const STATE_CODEC_VERSION: u32 = 4;

/// The oldest codec version [`Model::restore`] still reads: version 3 is version 4 without
/// the formulation byte (every polymer field of that time was `C`), version 2 is version 3
/// without the pair section (a case of that time held at most one particle, so no pair
/// history); both resume bit-identically.
pub const OLDEST_STATE_CODEC_VERSION: u32 = 2;

/// Why a state could not be restored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RestoreError {
    /// The bytes end before the state does.
    #[error("the state ends early: {what} needs {needed} bytes at offset {at}, {left} left")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Offset.
        at: usize,
        /// Bytes needed.
        needed: usize,
        /// Bytes left.
        left: usize,
    },
    /// Written by another codec version.
    #[error(
        "state codec version {found}; this build reads versions {OLDEST_STATE_CODEC_VERSION} to {STATE_CODEC_VERSION}"
    )]
    Codec {
        /// Version found.
        found: u32,
    },
    /// The state is not one of this model (grid, fluid or particles differ).
    #[error("the state does not fit this model: {0}")]
    Mismatch(String),
    /// The configuration or scene is invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// The formulation byte of a polymer's field: `C = B − I`.
const FORMULATION_CONFORMATION: u8 = 0;
/// The formulation byte of a polymer's field: `Ψ = log B`.
const FORMULATION_LOG: u8 = 1;

/// Values converted per write call.
const CHUNK: usize = 8192;

fn put_u64<W: Write>(w: &mut W, x: u64) -> io::Result<()> {
    w.write_all(&x.to_le_bytes())
}

fn put_f64s<W: Write>(w: &mut W, xs: &[f64]) -> io::Result<()> {
    let mut buf = vec![0u8; 8 * CHUNK.min(xs.len())];
    for chunk in xs.chunks(CHUNK) {
        for (b, x) in buf.chunks_exact_mut(8).zip(chunk) {
            b.copy_from_slice(&x.to_le_bytes());
        }
        w.write_all(&buf[..8 * chunk.len()])?;
    }
    Ok(())
}

fn put_array<W: Write>(w: &mut W, xs: &[f64]) -> io::Result<()> {
    put_u64(w, xs.len() as u64)?;
    put_f64s(w, xs)
}

/// A cell or face field in its memory layout ([`Grid::stride`]), written as [`put_array`]
/// writes its values without the plane padding: the bytes do not depend on the padding.
fn put_field<W: Write>(w: &mut W, grid: &Grid, xs: &[f64]) -> io::Result<()> {
    let planes = xs.len() / grid.stride();
    put_u64(w, (planes * grid.plane()) as u64)?;
    for j in 0..planes {
        put_f64s(w, &xs[grid.plane_range(j)])?;
    }
    Ok(())
}

fn array_len(values: usize) -> u64 {
    8 + 8 * values as u64
}

/// Fixed `f64`s per particle besides its multipliers: position, quaternion, U, ω, Uⁿ, ωⁿ and
/// the two wall springs.
const PARTICLE_SCALARS: usize = 3 + 4 + 3 + 3 + 3 + 3 + 6;

/// `f64`s per pair history besides its key: spring, normal, two warm-start points.
const PAIR_SCALARS: usize = 3 + 3 + 6;

/// Bytes of one pair history in the state: the key (4 × 8) and [`PAIR_SCALARS`] values.
pub const PAIR_STATE_BYTES: u64 = 4 * 8 + 8 * PAIR_SCALARS as u64;

/// Bytes [`Model::encode_state`] writes for a model of `grid` (with the conformation tensor
/// when `polymer`) and particles of these node counts, once it has stepped (the AB2 history
/// is stored from step 1 on): what a run's checkpoints hold, known before anything is
/// allocated, with no pair history held (each candidate pair of a scene of two particles or
/// more adds [`PAIR_STATE_BYTES`]). Equal to [`Model::encoded_state_len`] of such a model
/// (unit test).
pub fn encoded_state_len_of(grid: &Grid, polymer: bool, particle_nodes: &[usize]) -> u64 {
    let (n, nv) = (grid.cells(), grid.v_values());
    let mut len = 4 + 8 + 3 * 8 + 8;
    len += 3 * array_len(n) + array_len(nv);
    len += 1 + if polymer { 1 + array_len(6 * n) } else { 0 };
    len += 1 + 2 * array_len(n) + array_len(nv);
    len += particle_nodes
        .iter()
        .map(|&nodes| 8 * PARTICLE_SCALARS as u64 + array_len(3 * nodes))
        .sum::<u64>();
    len + 8
}

impl Model {
    /// Bytes [`Model::encode_state`] writes.
    pub fn encoded_state_len(&self) -> u64 {
        let s = self.state();
        let g = self.grid();
        // the values without the plane padding
        let values = |a: &[f64]| array_len(a.len() / g.stride() * g.plane());
        let mut n = 4 + 8 + 3 * 8 + 8;
        n += [&s.u, &s.v, &s.w, &s.p]
            .iter()
            .map(|a| values(a.as_slice()))
            .sum::<u64>();
        n += 1 + s
            .conf
            .as_ref()
            .map_or(0, |_| 1 + array_len(ConfLayout::of(self.grid()).values()));
        n += 1 + s
            .g_prev
            .as_ref()
            .map_or(0, |gp| gp.iter().map(|a| values(a.as_slice())).sum());
        n += s
            .particles
            .iter()
            .map(|p| 8 * PARTICLE_SCALARS as u64 + array_len(3 * p.multiplier.len()))
            .sum::<u64>();
        n + 8 + PAIR_STATE_BYTES * s.pairs.len() as u64
    }

    /// Writes the checkpoint state (layout in the module documentation) into `w`.
    pub fn encode_state<W: Write>(&self, w: &mut W) -> io::Result<()> {
        let s = self.state();
        let g = self.grid();
        w.write_all(&STATE_CODEC_VERSION.to_le_bytes())?;
        put_u64(w, s.step)?;
        for n in [g.nx, g.ny, g.nz] {
            put_u64(w, n as u64)?;
        }
        put_u64(w, s.particles.len() as u64)?;
        for a in [&s.u, &s.v, &s.w, &s.p] {
            put_field(w, g, a)?;
        }
        match (&s.conf, &s.log_conf) {
            (Some(c), psi) => {
                // the values without the layout's padding, plane by plane
                w.write_all(&[1])?;
                let (tag, c) = match psi {
                    Some(psi) => (FORMULATION_LOG, psi),
                    None => (FORMULATION_CONFORMATION, c),
                };
                w.write_all(&[tag])?;
                let layout = ConfLayout::of(g);
                put_u64(w, layout.values() as u64)?;
                for range in layout.component_planes() {
                    put_f64s(w, &c[range])?;
                }
            }
            (None, _) => w.write_all(&[0])?,
        }
        match &s.g_prev {
            Some(gp) => {
                w.write_all(&[1])?;
                for a in gp {
                    put_field(w, g, a)?;
                }
            }
            None => w.write_all(&[0])?,
        }
        for p in &s.particles {
            let prev = p.previous;
            let mut scalars = Vec::with_capacity(PARTICLE_SCALARS);
            scalars.extend_from_slice(&p.position);
            scalars.extend_from_slice(&p.orientation.q);
            scalars.extend_from_slice(&p.motion.velocity);
            scalars.extend_from_slice(&p.motion.omega);
            scalars.extend_from_slice(&prev.velocity);
            scalars.extend_from_slice(&prev.omega);
            scalars.extend(p.wall_springs.iter().flatten());
            put_f64s(w, &scalars)?;
            let flat: Vec<f64> = p.multiplier.iter().flatten().copied().collect();
            put_array(w, &flat)?;
        }
        put_u64(w, s.pairs.len() as u64)?;
        for p in &s.pairs {
            put_u64(w, p.key.i as u64)?;
            put_u64(w, p.key.j as u64)?;
            for shift in p.key.image {
                w.write_all(&shift.to_le_bytes())?;
            }
            let mut scalars = Vec::with_capacity(PAIR_SCALARS);
            scalars.extend_from_slice(&p.spring);
            scalars.extend_from_slice(&p.normal);
            scalars.extend(p.warm.iter().flatten());
            put_f64s(w, &scalars)?;
        }
        Ok(())
    }

    /// Rebuilds a model of `cfg` and `scene` from [`Model::encode_state`]'s bytes: the state is
    /// taken as stored, the workspace is made anew. Refuses bytes of another codec version, a
    /// truncated state, and one whose grid, fluid or particles differ from `cfg` and `scene`.
    pub fn restore(cfg: ModelConfig, scene: &Scene, bytes: &[u8]) -> Result<Self, RestoreError> {
        let mut r = Reader { bytes, at: 0 };
        let version = u32::from_le_bytes(r.take::<4>("codec version")?);
        if !(OLDEST_STATE_CODEC_VERSION..=STATE_CODEC_VERSION).contains(&version) {
            return Err(RestoreError::Codec { found: version });
        }
        let step = r.u64("step")?;
        let grid = cfg.grid;
        let dims = [r.u64("nx")?, r.u64("ny")?, r.u64("nz")?];
        if dims != [grid.nx as u64, grid.ny as u64, grid.nz as u64] {
            return Err(RestoreError::Mismatch(format!(
                "grid {} x {} x {} stored, {} x {} x {} configured",
                dims[0], dims[1], dims[2], grid.nx, grid.ny, grid.nz
            )));
        }
        let count = r.u64("particle count")?;
        if count != scene.particles.len() as u64 {
            return Err(RestoreError::Mismatch(format!(
                "{count} particle(s) stored, {} in the scene",
                scene.particles.len()
            )));
        }
        // stored without the plane padding, placed in the layout's planes
        let (n, nv) = (grid.cells(), grid.v_values());
        let mut field = |what, len| r.array(what, Some(len)).map(|a| grid.pad_planes(&a));
        let u = field("u", n)?;
        let v = field("v", nv)?;
        let w = field("w", n)?;
        let p = field("p", n)?;
        let (conf, log_conf) = match (r.flag("conformation flag")?, cfg.fluid.polymer.is_some()) {
            (true, true) => {
                let tag = if version >= 4 {
                    u8::from_le_bytes(r.take::<1>("formulation")?)
                } else {
                    FORMULATION_CONFORMATION
                };
                let stored = match tag {
                    FORMULATION_CONFORMATION => Formulation::Conformation,
                    FORMULATION_LOG => Formulation::Log,
                    other => {
                        return Err(RestoreError::Mismatch(format!(
                            "formulation byte {other} (0: conformation, 1: log)"
                        )));
                    }
                };
                if stored != cfg.formulation {
                    return Err(RestoreError::Mismatch(format!(
                        "the {stored} formulation stored, the {} configured",
                        cfg.formulation
                    )));
                }
                let layout = ConfLayout::of(&grid);
                let field = layout.pad(&r.array("conformation", Some(layout.values()))?);
                match stored {
                    Formulation::Conformation => (Some(field), None),
                    Formulation::Log => {
                        let mut c = vec![0.0; layout.field_len()];
                        crate::logconf::recover(&grid, &field, &mut c);
                        (Some(c), Some(field))
                    }
                }
            }
            (false, false) => (None, None),
            (stored, _) => {
                return Err(RestoreError::Mismatch(format!(
                    "conformation {} but the fluid is {}",
                    if stored { "stored" } else { "absent" },
                    cfg.fluid.model_name()
                )));
            }
        };
        let g_prev = if r.flag("AB2 history flag")? {
            let mut field = |what, len| r.array(what, Some(len)).map(|a| grid.pad_planes(&a));
            Some([
                field("G previous (u)", n)?,
                field("G previous (v)", nv)?,
                field("G previous (w)", n)?,
            ])
        } else {
            None
        };
        if g_prev.is_none() != (step == 0) {
            return Err(RestoreError::Mismatch(format!(
                "step {step} with{} an AB2 history",
                if g_prev.is_some() { "" } else { "out" }
            )));
        }
        let mut particles = Vec::with_capacity(count as usize);
        for _ in 0..count {
            let x = r.f64s::<PARTICLE_SCALARS>("particle state")?;
            let v3 = |at: usize| [x[at], x[at + 1], x[at + 2]];
            let flat = r.array("particle multipliers", None)?;
            if flat.len() % 3 != 0 {
                return Err(RestoreError::Mismatch(format!(
                    "{} multiplier values (not 3 per node)",
                    flat.len()
                )));
            }
            particles.push(ParticleState {
                position: v3(0),
                orientation: Quaternion {
                    q: [x[3], x[4], x[5], x[6]],
                },
                motion: RigidMotion {
                    velocity: v3(7),
                    omega: v3(10),
                },
                multiplier: flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
                wall_springs: [v3(19), v3(22)],
                previous: RigidMotion {
                    velocity: v3(13),
                    omega: v3(16),
                },
            });
        }
        let pair_count = if version >= 3 {
            r.u64("pair count")?
        } else {
            0
        };
        // every pair history takes PAIR_STATE_BYTES: a count beyond the bytes left is refused
        // before anything is reserved
        let left = (bytes.len() - r.at) as u64;
        if pair_count > left / PAIR_STATE_BYTES {
            return Err(RestoreError::Truncated {
                what: "pair histories",
                at: r.at,
                needed: usize::try_from(pair_count.saturating_mul(PAIR_STATE_BYTES))
                    .unwrap_or(usize::MAX),
                left: left as usize,
            });
        }
        let mut pairs = Vec::with_capacity(pair_count as usize);
        for _ in 0..pair_count {
            let i = r.u64("pair i")?;
            let j = r.u64("pair j")?;
            let image = [
                i64::from_le_bytes(r.take::<8>("pair image x")?),
                i64::from_le_bytes(r.take::<8>("pair image z")?),
            ];
            let x = r.f64s::<PAIR_SCALARS>("pair history")?;
            let v3 = |at: usize| [x[at], x[at + 1], x[at + 2]];
            let index = |n: u64| {
                usize::try_from(n)
                    .map_err(|_| RestoreError::Mismatch(format!("pair index {n} out of range")))
            };
            pairs.push(PairState {
                key: PairKey {
                    i: index(i)?,
                    j: index(j)?,
                    image,
                },
                spring: v3(0),
                normal: v3(3),
                warm: [v3(6), v3(9)],
            });
        }
        if r.at != bytes.len() {
            return Err(RestoreError::Mismatch(format!(
                "{} bytes after the end of the state",
                bytes.len() - r.at
            )));
        }
        let state = State {
            u,
            v,
            w,
            p,
            conf,
            log_conf,
            g_prev,
            step,
            particles,
            pairs,
        };
        Model::from_checkpoint(cfg, scene, state).map_err(|e| {
            // a scene that builds but does not fit the stored particles
            if cfg.check().is_ok() {
                RestoreError::Mismatch(e.problems.join("; "))
            } else {
                RestoreError::Config(e)
            }
        })
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn slice(&mut self, what: &'static str, len: usize) -> Result<&[u8], RestoreError> {
        let left = self.bytes.len() - self.at;
        if len > left {
            return Err(RestoreError::Truncated {
                what,
                at: self.at,
                needed: len,
                left,
            });
        }
        let s = &self.bytes[self.at..self.at + len];
        self.at += len;
        Ok(s)
    }

    fn take<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], RestoreError> {
        Ok(self.slice(what, N)?.try_into().expect("length N"))
    }

    fn u64(&mut self, what: &'static str) -> Result<u64, RestoreError> {
        Ok(u64::from_le_bytes(self.take::<8>(what)?))
    }

    fn flag(&mut self, what: &'static str) -> Result<bool, RestoreError> {
        match self.take::<1>(what)?[0] {
            0 => Ok(false),
            1 => Ok(true),
            b => Err(RestoreError::Mismatch(format!("{what} = {b}, not 0 or 1"))),
        }
    }

    fn f64s<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], RestoreError> {
        let s = self.slice(what, 8 * N)?;
        let mut out = [0.0; N];
        for (x, b) in out.iter_mut().zip(s.chunks_exact(8)) {
            *x = f64::from_le_bytes(b.try_into().expect("8 bytes"));
        }
        Ok(out)
    }

    /// A length-prefixed array, of `expected` values when given.
    fn array(
        &mut self,
        what: &'static str,
        expected: Option<usize>,
    ) -> Result<Vec<f64>, RestoreError> {
        let len = self.u64(what)?;
        if let Some(e) = expected
            && len != e as u64
        {
            return Err(RestoreError::Mismatch(format!(
                "{what}: {len} values stored, {e} expected"
            )));
        }
        let bytes = usize::try_from(len)
            .ok()
            .and_then(|l| l.checked_mul(8))
            .ok_or(RestoreError::Mismatch(format!("{what}: length {len}")))?;
        let s = self.slice(what, bytes)?;
        Ok(s.chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::particles::{Motion, ParticleSpec, WallContact};
    use crate::{Fluid, Grid, InitialFlow, Polymer};

    fn giesekus(n: usize) -> ModelConfig {
        ModelConfig {
            grid: Grid::new(n, n, n, 1.0 / n as f64),
            fluid: Fluid {
                re: 0.5,
                eta_r: 0.091,
                polymer: Some(Polymer {
                    de: 1.0,
                    alpha: 0.2,
                }),
            },
            initial: InitialFlow::Rest,
            dt: 2e-3,
            conformation: Default::default(),
            formulation: Default::default(),
        }
    }

    fn scene() -> Scene {
        Scene {
            particles: vec![ParticleSpec {
                a: 0.25,
                b: 0.125,
                position: [0.5, 0.05, 0.5],
                axis: [0.0, 0.31, 0.95],
                motion: Motion::Free,
                density_ratio: 1.0,
            }],
            spacing: 1.0,
            contact: WallContact::default(),
            kernel: Default::default(),
        }
    }

    fn encode(m: &Model) -> Vec<u8> {
        let mut out = Vec::new();
        m.encode_state(&mut out).unwrap();
        assert_eq!(out.len() as u64, m.encoded_state_len());
        out
    }

    /// The length known from the plan is the length written, with and without a polymer and
    /// a particle, on a grid that is not a cube.
    #[test]
    fn the_planned_state_length_is_the_encoded_one() {
        for (polymer, with_particle) in [(true, true), (true, false), (false, true), (false, false)]
        {
            let mut cfg = giesekus(8);
            cfg.grid = Grid::new(10, 8, 12, 1.0 / 8.0);
            if !polymer {
                cfg.fluid = Fluid::newtonian(0.5);
            }
            let scene = if with_particle {
                scene()
            } else {
                Scene::default()
            };
            let mut m = Model::with_scene(cfg, &scene).unwrap();
            m.step();
            let nodes = m.plan().particle_nodes.clone();
            assert_eq!(nodes.len(), usize::from(with_particle));
            assert_eq!(
                encoded_state_len_of(&cfg.grid, polymer, &nodes),
                encode(&m).len() as u64,
                "polymer {polymer}, particle {with_particle}"
            );
        }
    }

    /// On a grid whose conformation planes are padded in memory ([`ConfLayout`]), the
    /// checkpoint holds the `6·nx·ny·nz` values in storage order without the padding (the
    /// bytes of an unpadded layout, so checkpoints of either layout restore in the other),
    /// and restores them into the padded layout.
    #[test]
    fn the_conformation_is_stored_without_the_layout_padding() {
        let mut cfg = giesekus(8);
        cfg.grid = Grid::new(32, 4, 16, 0.25);
        let mut m = Model::with_scene(cfg, &Scene::default()).unwrap();
        let layout = ConfLayout::of(&cfg.grid);
        assert!(
            layout.field_len() > layout.values(),
            "not a test: no padding"
        );
        let values: Vec<f64> = (0..layout.values()).map(|r| r as f64 * 1e-3).collect();
        *m.state_mut().conf.as_mut().unwrap() = layout.pad(&values);
        let bytes = encode(&m);
        let (n, nv) = (cfg.grid.cells(), cfg.grid.v_len());
        // after the polymer flag and the formulation byte
        let at = (4 + 8 + 3 * 8 + 8 + 3 * array_len(n) + array_len(nv) + 1) as usize;
        assert_eq!(bytes[at], FORMULATION_CONFORMATION);
        let at = at + 1;
        let mut want = (values.len() as u64).to_le_bytes().to_vec();
        for x in &values {
            want.extend_from_slice(&x.to_le_bytes());
        }
        assert_eq!(&bytes[at..at + want.len()], &want[..]);
        let back = Model::restore(cfg, &Scene::default(), &bytes).unwrap();
        assert_eq!(back.state(), m.state());
    }

    /// The plane padding of the cell and face fields ([`Grid::stride`]) changes no bit: a
    /// Giesekus model with a free spheroid (conformation form in `f64` and in `f32`
    /// arithmetic, log form), stepped with unpadded planes and with planes padded by 3, 11
    /// (more than a row) and the rule's [`crate::grid::VELOCITY_PLANE_PAD`] values, on 1 and 2
    /// threads, writes byte-identical checkpoints (of the planned length) and the same
    /// samples, particle samples, cell fields and profiles, and its padding stays zero; the
    /// unpadded model's checkpoint restores into a padded one, which steps on bit for bit.
    #[test]
    fn the_plane_padding_changes_no_bit() {
        use crate::ConformationArithmetic;
        let scene = scene();
        let variants = [
            (ConformationArithmetic::F64, Formulation::Conformation),
            (ConformationArithmetic::F32, Formulation::Conformation),
            (ConformationArithmetic::F64, Formulation::Log),
        ];
        for (conformation, formulation) in variants {
            let cfg_of = |pad: usize| ModelConfig {
                grid: Grid::new(10, 8, 12, 1.0 / 8.0).with_plane_pad(pad),
                initial: InitialFlow::Couette,
                conformation,
                formulation,
                ..giesekus(8)
            };
            let pool = |threads: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap()
            };
            let run = |pad: usize, threads: usize, steps: u64| {
                pool(threads).install(|| {
                    let mut m = Model::with_scene(cfg_of(pad), &scene).unwrap();
                    while m.state().step < steps {
                        m.step();
                    }
                    m
                })
            };
            let observe = |m: &Model| {
                let (g, s) = (*m.grid(), m.state());
                let mut fields = vec![&s.u, &s.v, &s.w, &s.p];
                fields.extend(s.g_prev.iter().flatten());
                assert_eq!(fields.len(), 7, "with the AB2 history");
                for f in fields {
                    assert_eq!(f.len() % g.stride(), 0);
                    for p in f.chunks_exact(g.stride()) {
                        assert!(p[g.plane()..].iter().all(|&x| x == 0.0), "padding not zero");
                    }
                }
                let nodes = m.plan().particle_nodes.clone();
                let bytes = encode(m);
                assert_eq!(encoded_state_len_of(&g, true, &nodes), bytes.len() as u64);
                (
                    bytes,
                    m.sample(),
                    m.particle_samples(),
                    m.cell_fields(),
                    m.profiles(),
                )
            };
            let what = format!("{conformation:?}, {formulation:?}");
            let reference = observe(&run(0, 1, 4));
            for pad in [3, 11, crate::grid::VELOCITY_PLANE_PAD] {
                for threads in [1, 2] {
                    let got = observe(&run(pad, threads, 4));
                    let at = format!("{what}, pad {pad}, {threads} threads");
                    assert!(got.0 == reference.0, "{at}: checkpoint");
                    assert_eq!(got.1, reference.1, "{at}: sample");
                    assert_eq!(got.2, reference.2, "{at}: particle samples");
                    assert!(got.3 == reference.3, "{at}: cell fields");
                    assert!(got.4 == reference.4, "{at}: profiles");
                }
            }
            let resumed = pool(2).install(|| {
                let mut m = Model::restore(
                    cfg_of(crate::grid::VELOCITY_PLANE_PAD),
                    &scene,
                    &reference.0,
                )
                .unwrap();
                m.step();
                m.step();
                encode(&m)
            });
            assert!(
                resumed == encode(&run(0, 1, 6)),
                "{what}: resumed across paddings"
            );
        }
    }

    /// Stepping a restored model gives the same bits as stepping the original, at every
    /// start-up stage (before the first step, during the backward-Euler steps, after).
    #[test]
    fn a_restored_model_steps_bit_identically() {
        let cfg = giesekus(8);
        let scene = scene();
        let mut a = Model::with_scene(cfg, &scene).unwrap();
        for stop in [0, 2, 5] {
            while a.state().step < stop {
                a.step();
            }
            let bytes = encode(&a);
            let mut b = Model::restore(cfg, &scene, &bytes).unwrap();
            assert_eq!(b.state(), a.state());
            assert_eq!(encode(&b), bytes);
            let mut a2 = Model::restore(cfg, &scene, &bytes).unwrap();
            for _ in 0..3 {
                a2.step();
                b.step();
            }
            assert_eq!(encode(&a2), encode(&b));
        }
        let mut c = Model::restore(cfg, &scene, &encode(&a)).unwrap();
        for _ in 0..3 {
            a.step();
            c.step();
        }
        assert_eq!(encode(&a), encode(&c));
    }

    /// The wall contact's tangential springs are state: a particle pressed against the moving
    /// top wall from the first step builds up a spring, and a model restored mid-contact steps
    /// on bit-identically.
    #[test]
    fn a_restored_model_in_wall_contact_steps_bit_identically() {
        let cfg = giesekus(8);
        let mut scene = scene();
        // half-width 0.142 along y: a gap of 0.05 < d_c = h = 0.125
        scene.particles[0].position[1] = 0.5 - 0.142 - 0.05;
        let mut a = Model::with_scene(cfg, &scene).unwrap();
        for _ in 0..4 {
            a.step();
        }
        assert_ne!(a.state().particles[0].wall_springs[1], [0.0; 3]);
        let mut b = Model::restore(cfg, &scene, &encode(&a)).unwrap();
        assert_eq!(b.state(), a.state());
        for _ in 0..3 {
            a.step();
            b.step();
        }
        assert_eq!(encode(&a), encode(&b));
    }

    /// The pair histories are state: two spheroids brought within d_c of each other by the
    /// shear load their pair's tangential spring and carry a Lin–Han warm start; a model
    /// restored in the middle of that contact steps on bit-identically, and a history that
    /// names a particle the scene lacks is refused.
    #[test]
    fn a_restored_model_in_pair_contact_steps_bit_identically() {
        let cfg = ModelConfig {
            initial: InitialFlow::Couette,
            ..giesekus(8)
        };
        let mut scene = scene();
        scene.particles[0].position = [0.6, -0.14, 0.5];
        scene.particles[0].axis = [1.0, 0.0, 0.0];
        scene.particles.push(ParticleSpec {
            position: [0.4, 0.14, 0.5],
            axis: [0.95, 0.31, 0.0],
            ..scene.particles[0]
        });
        let mut a = Model::with_scene(cfg, &scene).unwrap();
        for _ in 0..6 {
            a.step();
        }
        let pairs = &a.state().pairs;
        assert!(
            pairs
                .iter()
                .any(|p| p.spring != [0.0; 3] && p.warm != [[0.0; 3]; 2]),
            "no pair in contact: {pairs:?}"
        );
        let n_pairs = pairs.len();
        let bytes = encode(&a);
        let mut b = Model::restore(cfg, &scene, &bytes).unwrap();
        assert_eq!(b.state(), a.state());
        assert_eq!(encode(&b), bytes);
        for _ in 0..4 {
            a.step();
            b.step();
        }
        assert_eq!(encode(&a), encode(&b));
        // a pair history (i = 0, j = 1) for a scene of one particle fewer does not fit
        let mut one = scene.clone();
        one.particles.pop();
        assert!(Model::restore(cfg, &one, &bytes).is_err());
        // nor does a count of pair histories beyond the bytes
        let mut cut = bytes.clone();
        let at = cut.len() - n_pairs * PAIR_STATE_BYTES as usize - 8;
        cut[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(matches!(
            Model::restore(cfg, &scene, &cut).unwrap_err(),
            RestoreError::Truncated { .. }
        ));
    }

    /// `bytes` (version 4, with a polymer) as version 3 wrote them: without the formulation
    /// byte after the polymer flag.
    fn as_version_3(m: &Model, bytes: &[u8]) -> Vec<u8> {
        let s = m.state();
        let at = 4
            + 8
            + 3 * 8
            + 8
            + [&s.u, &s.v, &s.w, &s.p]
                .iter()
                .map(|a| array_len(a.len()) as usize)
                .sum::<usize>()
            + 1;
        assert_eq!(bytes[at], FORMULATION_CONFORMATION);
        let mut v3 = bytes[..at].to_vec();
        v3.extend_from_slice(&bytes[at + 1..]);
        v3[..4].copy_from_slice(&3u32.to_le_bytes());
        v3
    }

    /// A state of codec version 3 (before the formulation byte) restores and steps on
    /// bit-identically; a formulation byte other than the two is refused.
    #[test]
    fn a_version_3_state_restores_and_steps_on_bit_identically() {
        let cfg = giesekus(8);
        let scene = scene();
        let mut a = Model::with_scene(cfg, &scene).unwrap();
        for _ in 0..3 {
            a.step();
        }
        let bytes = encode(&a);
        let v3 = as_version_3(&a, &bytes);
        let mut b = Model::restore(cfg, &scene, &v3).unwrap();
        assert_eq!(b.state(), a.state());
        for _ in 0..3 {
            a.step();
            b.step();
        }
        assert_eq!(encode(&a), encode(&b));
        // the formulation byte sits where version 3 had the first byte of the C array
        let at = bytes.len() - v3.len();
        assert_eq!(at, 1);
        let mut bad = bytes.clone();
        let s = a.state();
        let tag = 4
            + 8
            + 3 * 8
            + 8
            + [&s.u, &s.v, &s.w, &s.p]
                .iter()
                .map(|x| array_len(x.len()) as usize)
                .sum::<usize>()
            + 1;
        bad[tag] = 7;
        assert!(matches!(
            Model::restore(cfg, &scene, &bad).unwrap_err(),
            RestoreError::Mismatch(_)
        ));
    }

    /// A state of codec version 2 (before the pair histories: version 3 without the pair
    /// count) restores and steps on bit-identically.
    #[test]
    fn a_version_2_state_restores_and_steps_on_bit_identically() {
        let cfg = giesekus(8);
        let scene = scene();
        let mut a = Model::with_scene(cfg, &scene).unwrap();
        for _ in 0..3 {
            a.step();
        }
        let bytes = as_version_3(&a, &encode(&a));
        let mut v2 = bytes[..bytes.len() - 8].to_vec();
        v2[..4].copy_from_slice(&2u32.to_le_bytes());
        let mut b = Model::restore(cfg, &scene, &v2).unwrap();
        assert_eq!(b.state(), a.state());
        for _ in 0..3 {
            a.step();
            b.step();
        }
        assert_eq!(encode(&a), encode(&b));
        // version 2 had no pair count: left there, it is 8 bytes too many
        let mut extra = bytes.clone();
        extra[..4].copy_from_slice(&2u32.to_le_bytes());
        assert!(matches!(
            Model::restore(cfg, &scene, &extra).unwrap_err(),
            RestoreError::Mismatch(_)
        ));
    }

    #[test]
    fn restore_refuses_other_versions_truncation_and_other_models() {
        let cfg = giesekus(8);
        let scene = scene();
        let mut m = Model::with_scene(cfg, &scene).unwrap();
        m.step();
        let bytes = encode(&m);
        let mut other = bytes.clone();
        other[0] = 9;
        assert_eq!(
            Model::restore(cfg, &scene, &other).unwrap_err(),
            RestoreError::Codec { found: 9 }
        );
        assert!(matches!(
            Model::restore(cfg, &scene, &bytes[..bytes.len() - 5]).unwrap_err(),
            RestoreError::Truncated { .. }
        ));
        assert!(matches!(
            Model::restore(cfg, &Scene::default(), &bytes).unwrap_err(),
            RestoreError::Mismatch(_)
        ));
        assert!(matches!(
            Model::restore(giesekus(12), &scene, &bytes).unwrap_err(),
            RestoreError::Mismatch(_)
        ));
        let newtonian = ModelConfig {
            fluid: Fluid::newtonian(0.5),
            ..cfg
        };
        assert!(matches!(
            Model::restore(newtonian, &scene, &bytes).unwrap_err(),
            RestoreError::Mismatch(_)
        ));
    }
}
