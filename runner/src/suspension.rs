//! The suspension statistics of the paper's §3.2, over the time windows of
//! `[output] particle_windows`: the PDF of the angle α between each particle's axis and the
//! flow direction (`alpha_pdf.csv`), the particle volume-fraction profile φ(y) across the gap
//! (`phi_profile.csv`), and the particles at the last sample of each window
//! (`window_particles.csv`).
//!
//! A window takes every sample whose step lies in its steps (`WindowSteps`); it is written
//! once the run reaches its last step, the rows of every window appended and flushed. The
//! statistics are a function of the samples alone, and the samples are in `series.csv` and
//! `particles.csv`, which every checkpoint embeds (in shortest round-trip form, so the
//! numbers read back bit for bit): a resumed run replays them through the same accumulation
//! ([`Windows::replay`]) and writes the same bytes as a run never stopped.

use std::f64::consts::PI;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use shearflow_solver::particles::ParticleSample;

use crate::checkpoint::RunOutputs;
use crate::plan::{RunPlan, WindowSteps};
use crate::run::{RunError, fmt_float, fmt_time, push_particle_values};

/// The PDF of the axis angle α to the flow direction, per window.
pub const ALPHA_PDF_NAME: &str = "alpha_pdf.csv";
/// The particle volume-fraction profile φ(y) across the gap, per window.
pub const PHI_PROFILE_NAME: &str = "phi_profile.csv";
/// The particles at the last sample of each window.
pub const WINDOW_PARTICLES_NAME: &str = "window_particles.csv";
/// Header of `alpha_pdf.csv`: one row per 10° bin per window.
pub const ALPHA_PDF_HEADER: &str = "window,t_start,t_end,samples,alpha_lo,alpha_hi,count,fraction";
/// Header of `phi_profile.csv`: one row per bin across the gap per window.
pub const PHI_PROFILE_HEADER: &str = "window,t_start,t_end,samples,y_lo,y_hi,phi";
/// Header of `window_particles.csv`: one row per particle per window.
pub const WINDOW_PARTICLES_HEADER: &str = "window,t,step,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz";
/// Bins of the α-PDF: 10° each over [0°, 90°].
pub const ALPHA_BINS: usize = 9;

/// The angle α, in degrees in [0, 90], between the axis `p` and the flow direction x, the
/// axis taken as a director (p and −p are the same orientation): `atan2(√(p_y² + p_z²), |p_x|)`,
/// well conditioned at every angle and for an axis of any length.
pub fn alpha_degrees(axis: [f64; 3]) -> f64 {
    let across = (axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    across.atan2(axis[0].abs()).to_degrees()
}

/// The α-PDF bin of `axis`: bin k holds 10k° ≤ α < 10(k + 1)°, the last one 80° ≤ α ≤ 90°.
pub fn alpha_bin(axis: [f64; 3]) -> usize {
    ((alpha_degrees(axis) / 10.0).floor() as usize).min(ALPHA_BINS - 1)
}

/// The cross-sections of a spheroid by the planes y = const: an ellipse of area
/// `A(y) = A₀ (1 − (y − y_c)²/h²)` within the half-height h of the centre, none beyond.
///
/// With the semi-axes a along the unit axis p and b, b across it, the body is
/// `xᵀ M x ≤ 1` with `M⁻¹ = b² I + (a² − b²) p pᵀ`; its half-height along y is
/// `h = √(M⁻¹_yy) = √(b² + (a² − b²) p_y²)`, and since the volume `∫A dy = (4/3) A₀ h` is
/// `(4/3) π a b²`, the central area is `A₀ = π a b² / h`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sections {
    /// Height of the centre.
    pub centre: f64,
    /// Half-height h along y.
    pub half_height: f64,
    /// Area A₀ of the section through the centre.
    pub central_area: f64,
}

impl Sections {
    /// The sections of the spheroid of semi-axes `a` (along `axis`, normalised here), `b`,
    /// `b`, centred at height `centre`.
    pub fn of(a: f64, b: f64, axis: [f64; 3], centre: f64) -> Self {
        let p = Vector3::from(axis).normalize();
        let m_inv = Matrix3::identity() * (b * b) + p * p.transpose() * (a * a - b * b);
        let half_height = m_inv[(1, 1)].sqrt();
        Self {
            centre,
            half_height,
            central_area: PI * a * b * b / half_height,
        }
    }

    /// The volume below the plane y: `∫ A dy` from the bottom of the body, as
    /// `A₀ (u − u³/(3h²))` of `u = y − y_c` clamped to [−h, h], plus half the volume.
    fn below(&self, y: f64) -> f64 {
        let h = self.half_height;
        let u = (y - self.centre).clamp(-h, h);
        self.central_area * (u - u * u * u / (3.0 * h * h))
    }

    /// The volume between the planes `y0 <= y1`.
    pub fn volume_between(&self, y0: f64, y1: f64) -> f64 {
        self.below(y1) - self.below(y0)
    }
}

/// What a window has gathered so far.
#[derive(Debug, Clone, Default)]
struct Accumulator {
    samples: u64,
    counts: [u64; ALPHA_BINS],
    /// Particle volume per φ bin, summed over the samples.
    volume: Vec<f64>,
    /// The last sample taken: its step and the particles.
    last: Option<(u64, Vec<ParticleSample>)>,
}

/// One output file, appended and flushed.
struct Csv {
    path: PathBuf,
    file: BufWriter<File>,
}

impl Csv {
    fn create(path: PathBuf, header: &str) -> Result<Self, RunError> {
        let io = |source| RunError::Io {
            path: path.clone(),
            source,
        };
        let mut file = BufWriter::new(File::create(&path).map_err(io)?);
        file.write_all(header.as_bytes())
            .and_then(|_| file.write_all(b"\n"))
            .and_then(|_| file.flush())
            .map_err(io)?;
        Ok(Self { path, file })
    }

    fn append(&mut self, rows: &str) -> Result<(), RunError> {
        self.file
            .write_all(rows.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|source| RunError::Io {
                path: self.path.clone(),
                source,
            })
    }
}

/// The windows of a run, their accumulators and their three files.
pub(crate) struct Windows {
    windows: Vec<WindowSteps>,
    /// Semi-axes `(a, b)` of each particle, in scene order.
    shapes: Vec<(f64, f64)>,
    dt: f64,
    /// The planes between the φ bins, bottom wall to top: `ly · k / bins − ly / 2`.
    edges: Vec<f64>,
    bins: usize,
    /// The volume of one bin's slab, `lx · lz · ly / bins`.
    slab_volume: f64,
    /// The first window not yet written.
    next: usize,
    accumulators: Vec<Accumulator>,
    alpha: Csv,
    phi: Csv,
    particles: Csv,
}

impl Windows {
    /// The windows of `plan` with their files created in `out` (headers only), or `None`
    /// when the case asks for none.
    pub(crate) fn create(plan: &RunPlan, out: &Path) -> Result<Option<Self>, RunError> {
        let windows = plan.particle_windows();
        let Some(bins) = plan.case.output.phi_bins.filter(|_| !windows.is_empty()) else {
            return Ok(None);
        };
        let bins = bins as usize;
        let domain = plan.case.domain;
        Ok(Some(Self {
            accumulators: vec![Accumulator::default(); windows.len()],
            windows,
            shapes: plan.scene.particles.iter().map(|p| (p.a, p.b)).collect(),
            dt: plan.model.dt,
            edges: bin_edges(domain.ly, bins),
            bins,
            slab_volume: domain.lx * domain.lz * (domain.ly / bins as f64),
            next: 0,
            alpha: Csv::create(out.join(ALPHA_PDF_NAME), ALPHA_PDF_HEADER)?,
            phi: Csv::create(out.join(PHI_PROFILE_NAME), PHI_PROFILE_HEADER)?,
            particles: Csv::create(out.join(WINDOW_PARTICLES_NAME), WINDOW_PARTICLES_HEADER)?,
        }))
    }

    /// The files, in the order of their names.
    pub(crate) fn paths(&self) -> [(&'static str, &Path); 3] {
        [
            (ALPHA_PDF_NAME, &self.alpha.path),
            (PHI_PROFILE_NAME, &self.phi.path),
            (WINDOW_PARTICLES_NAME, &self.particles.path),
        ]
    }

    /// Takes the sample of `step` into every window that holds the step.
    pub(crate) fn observe(&mut self, step: u64, samples: &[ParticleSample]) {
        for w in self.next..self.windows.len() {
            let window = self.windows[w];
            if window.first > step {
                break;
            }
            if step > window.last {
                continue;
            }
            let acc = &mut self.accumulators[w];
            if acc.volume.is_empty() {
                acc.volume = vec![0.0; self.bins];
            }
            acc.samples += 1;
            for (p, &(a, b)) in samples.iter().zip(&self.shapes) {
                acc.counts[alpha_bin(p.axis)] += 1;
                let s = Sections::of(a, b, p.axis, p.position[1]);
                add_slab_volumes(&s, &self.edges, &mut acc.volume);
            }
            acc.last = Some((step, samples.to_vec()));
        }
    }

    /// Writes every window whose last step is at or before `step`, in order.
    pub(crate) fn finish_through(&mut self, step: u64) -> Result<(), RunError> {
        while self.next < self.windows.len() && self.windows[self.next].last <= step {
            let w = self.next;
            let acc = std::mem::take(&mut self.accumulators[w]);
            let (alpha, phi, particles) = self.rows(w, &acc);
            self.alpha.append(&alpha)?;
            self.phi.append(&phi)?;
            self.particles.append(&particles)?;
            self.next += 1;
        }
        Ok(())
    }

    /// The rows of window `w` in the three files.
    fn rows(&self, w: usize, acc: &Accumulator) -> (String, String, String) {
        let window = &self.windows[w];
        let lead = format!(
            "{w},{},{},{}",
            fmt_float(window.t_start),
            fmt_float(window.t_end),
            acc.samples
        );
        let mut alpha = String::new();
        let total: u64 = acc.counts.iter().sum();
        for (k, &count) in acc.counts.iter().enumerate() {
            let fraction = if total == 0 {
                0.0
            } else {
                count as f64 / total as f64
            };
            alpha.push_str(&format!(
                "{lead},{},{},{count},{}\n",
                10 * k,
                10 * (k + 1),
                fmt_float(fraction)
            ));
        }
        let mut phi = String::new();
        let norm = acc.samples.max(1) as f64 * self.slab_volume;
        for k in 0..self.bins {
            let volume = acc.volume.get(k).copied().unwrap_or(0.0);
            phi.push_str(&format!(
                "{lead},{},{},{}\n",
                fmt_float(self.edges[k]),
                fmt_float(self.edges[k + 1]),
                fmt_float(volume / norm)
            ));
        }
        let mut particles = String::new();
        if let Some((step, samples)) = &acc.last {
            let t = fmt_time(*step as f64 * self.dt);
            for (id, p) in samples.iter().enumerate() {
                particles.push_str(&format!("{w},{t},{step},{id}"));
                push_particle_values(&mut particles, p);
                particles.push('\n');
            }
        }
        (alpha, phi, particles)
    }

    /// Replays the samples of `record` (the outputs of a checkpoint at `step`): every window
    /// written up to `step` is written again and the open ones hold what they held then.
    /// The steps come from `series.csv`, the particles from `particles.csv`, read back bit
    /// for bit (both are written in shortest round-trip form).
    pub(crate) fn replay(
        &mut self,
        record: &RunOutputs,
        step: u64,
        checkpoint: &Path,
    ) -> Result<(), RunError> {
        let malformed = |reason: String| -> RunError {
            crate::checkpoint::CheckpointError::Malformed {
                path: checkpoint.to_path_buf(),
                reason,
            }
            .into()
        };
        let series = std::str::from_utf8(&record.series_csv)
            .map_err(|_| malformed(format!("{} is not UTF-8", crate::SERIES_NAME)))?;
        let particles = record
            .particles_csv
            .as_deref()
            .map(std::str::from_utf8)
            .transpose()
            .map_err(|_| malformed(format!("{} is not UTF-8", crate::PARTICLES_NAME)))?
            .ok_or_else(|| malformed(format!("{} is missing", crate::PARTICLES_NAME)))?;
        let mut rows = particles.lines().skip(1);
        let n = self.shapes.len();
        let mut samples = Vec::with_capacity(n);
        for (k, line) in series.lines().skip(1).enumerate() {
            let sample_step: u64 = line
                .split(',')
                .nth(1)
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| {
                    malformed(format!("{} row {} has no step", crate::SERIES_NAME, k + 1))
                })?;
            samples.clear();
            for id in 0..n {
                let row = rows.next().ok_or_else(|| {
                    malformed(format!(
                        "{} ends before sample {k}, particle {id}",
                        crate::PARTICLES_NAME
                    ))
                })?;
                samples.push(parse_particle(row).ok_or_else(|| {
                    malformed(format!("{}: unreadable row {row:?}", crate::PARTICLES_NAME))
                })?);
            }
            self.finish_through(sample_step.saturating_sub(1))?;
            self.observe(sample_step, &samples);
            self.finish_through(sample_step)?;
        }
        self.finish_through(step)
    }
}

/// The `bins + 1` planes between the bins of φ(y) across a gap of height `ly`, bottom wall
/// to top: `ly · k / bins − ly / 2`.
fn bin_edges(ly: f64, bins: usize) -> Vec<f64> {
    (0..=bins)
        .map(|k| ly * (k as f64 / bins as f64) - 0.5 * ly)
        .collect()
}

/// Adds the volume of the body between each pair of neighbouring `edges` to its bin of
/// `volume` (`edges.len() = volume.len() + 1`, equal spacing): the bins it reaches (and one
/// either side, which take exactly 0), each the difference of the volumes below its two
/// planes, so that the bins add up to the body's volume inside the walls.
fn add_slab_volumes(s: &Sections, edges: &[f64], volume: &mut [f64]) {
    let bins = volume.len();
    let (bottom, top) = (edges[0], edges[bins]);
    let height = (top - bottom) / bins as f64;
    let (lo, hi) = (s.centre - s.half_height, s.centre + s.half_height);
    if hi < bottom || lo > top {
        return;
    }
    let first = (((lo - bottom) / height).floor() as usize).saturating_sub(1);
    let last = (((hi - bottom) / height).floor() as usize + 1).min(bins - 1);
    let mut below = s.below(edges[first]);
    for k in first..=last {
        let above = s.below(edges[k + 1]);
        volume[k] += above - below;
        below = above;
    }
}

/// One `particles.csv` row (`t,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz`) back as a sample.
fn parse_particle(row: &str) -> Option<ParticleSample> {
    let mut values = [0.0; 12];
    let mut cols = row.split(',').skip(2);
    for v in &mut values {
        *v = cols.next()?.parse().ok()?;
    }
    if cols.next().is_some() {
        return None;
    }
    let v3 = |i: usize| [values[i], values[i + 1], values[i + 2]];
    Some(ParticleSample {
        position: v3(0),
        axis: v3(3),
        velocity: v3(6),
        omega: v3(9),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alpha_is_folded_into_zero_to_ninety_degrees_and_binned_by_ten() {
        let deg = |a: f64| a.to_radians();
        for (axis, alpha, bin) in [
            ([1.0, 0.0, 0.0], 0.0, 0),
            ([-1.0, 0.0, 0.0], 0.0, 0),
            ([0.0, 1.0, 0.0], 90.0, 8),
            ([0.0, 0.0, -1.0], 90.0, 8),
            ([deg(45.0).cos(), deg(45.0).sin(), 0.0], 45.0, 4),
            ([-deg(45.0).cos(), 0.0, deg(45.0).sin()], 45.0, 4),
            ([deg(15.0).cos(), 0.0, -deg(15.0).sin()], 15.0, 1),
            ([deg(89.0).cos(), deg(89.0).sin(), 0.0], 89.0, 8),
            // not normalised: the angle does not depend on the length
            ([2.0, 2.0, 0.0], 45.0, 4),
        ] {
            assert!(
                (alpha_degrees(axis) - alpha).abs() < 1e-12,
                "{axis:?}: {}",
                alpha_degrees(axis)
            );
            assert_eq!(alpha_bin(axis), bin, "{axis:?}");
        }
    }

    /// The volume of a spheroid between two planes when its axis lies along y (sections are
    /// circles of radius b √(1 − y²/a²)) or along x (ellipses of semi-axes a and b scaled by
    /// √(1 − y²/b²)), integrated by hand.
    fn exact_slab(a: f64, b: f64, along_y: bool, yc: f64, y0: f64, y1: f64) -> f64 {
        let (h, area0) = if along_y {
            (a, PI * b * b)
        } else {
            (b, PI * a * b)
        };
        let prim = |y: f64| {
            let u = (y - yc).clamp(-h, h);
            area0 * (u - u.powi(3) / (3.0 * h * h))
        };
        prim(y1) - prim(y0)
    }

    #[test]
    fn slab_volumes_are_the_integrals_of_the_analytic_sections() {
        let (a, b) = (0.25, 0.125);
        for (axis, along_y) in [([0.0, 1.0, 0.0], true), ([1.0, 0.0, 0.0], false)] {
            let s = Sections::of(a, b, axis, 0.1);
            let mut volume = vec![0.0; 16];
            let edges = bin_edges(1.0, 16);
            add_slab_volumes(&s, &edges, &mut volume);
            for (k, v) in volume.iter().enumerate() {
                let (y0, y1) = (edges[k], edges[k + 1]);
                assert_eq!(y0, -0.5 + k as f64 / 16.0);
                let exact = exact_slab(a, b, along_y, 0.1, y0, y1);
                assert!((v - exact).abs() <= 1e-15, "bin {k}: {v} vs {exact}");
            }
            let whole = 4.0 / 3.0 * PI * a * b * b;
            let sum: f64 = volume.iter().sum();
            assert!(
                (sum - whole).abs() <= 1e-15 * whole.max(1.0),
                "{sum} vs {whole}"
            );
        }
        // a tilted axis: half-height √(b² + (a² − b²) p_y²), the sum still the volume
        let p = [0.6, 0.8, 0.0];
        let s = Sections::of(a, b, p, 0.0);
        let expected = (b * b + (a * a - b * b) * 0.64_f64).sqrt();
        assert!((s.half_height - expected).abs() < 1e-15);
        assert!((s.volume_between(-1.0, 1.0) - 4.0 / 3.0 * PI * a * b * b).abs() < 1e-15);
    }

    #[test]
    fn a_particle_row_reads_back_bit_for_bit() {
        let p = ParticleSample {
            position: [0.1, -0.2 / 3.0, 1e-9],
            axis: [0.6, -0.0, 0.8],
            velocity: [1.0 / 3.0, 2e-5, -7e8],
            omega: [f64::MIN_POSITIVE, 0.0, -1.0],
        };
        let mut row = String::from("0.5,0");
        crate::run::push_particle_values(&mut row, &p);
        let back = parse_particle(&row).unwrap();
        let bits = |s: &ParticleSample| -> Vec<u64> {
            s.position
                .iter()
                .chain(&s.axis)
                .chain(&s.velocity)
                .chain(&s.omega)
                .map(|x| x.to_bits())
                .collect()
        };
        assert_eq!(bits(&back), bits(&p));
        assert!(parse_particle("0.5,0,1,2").is_none());
    }
}
