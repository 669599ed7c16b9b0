//! Optional outputs of a run (`[output]`): field snapshots for ParaView (VTK XML) and the
//! x–z averaged profiles (`profiles.csv`).
//!
//! Snapshots go into `OUT/fields/`: per snapshot `fields-{step:012}.vti` (ImageData, cell data
//! at the cell centres, the time as `TIME` field data) and, with particles,
//! `particles-{step:012}.vtp` (PolyData, one vertex per particle with its axis, semi-axes,
//! velocity and angular velocity as point data), and `fields.pvd`, the time series of every
//! snapshot up to the newest, rewritten (atomically) after each. The `.pvd` names its files
//! relative to its own directory, and every name is a valid artifact name, so a service run's
//! artifacts downloaded into one directory open as they are.
//!
//! The files are written here rather than with a VTK crate: vtkio (0.7.0-rc2, checked on
//! 2026-12-18) writes ImageData origin and spacing in single precision and has no `FieldData`,
//! so it cannot write the `TIME` of a snapshot. The format is VTK's XML with raw appended data
//! (`header_type="UInt64"`, little-endian): one block per array, each a u64 byte count and the
//! values.

use std::io::Write;
use std::path::{Path, PathBuf};

use shearflow_solver::particles::ParticleSample;
use shearflow_solver::{CellFields, Model, Profiles};

use crate::plan::Schedule;
use crate::run::{RunError, fmt_float, fmt_time};

/// The time series of a run (docs/case-format.md): one row per sample.
pub const SERIES_NAME: &str = "series.csv";
/// The particles' state per sample, written when the case has particles.
pub const PARTICLES_NAME: &str = "particles.csv";
/// The x–z averaged profiles, written when the case asks for them (`[output]`).
pub const PROFILES_NAME: &str = "profiles.csv";
/// The solver's provenance record of an attempt.
pub const PROVENANCE_NAME: &str = "provenance.json";
/// Sub-directory of a run's output directory holding the field snapshots.
pub const FIELDS_DIR: &str = "fields";
/// The time series of the snapshots, in [`FIELDS_DIR`].
pub const PVD_NAME: &str = "fields.pvd";
/// Header of `profiles.csv`: one row per cell plane per profile time.
pub const PROFILES_HEADER: &str = "t,y,u,b_xx,b_yy,b_zz,b_xy,b_xz,b_yz,tau_p_xy,tau_xy";

/// Extension of a field snapshot (VTK ImageData, [`fields_name`]).
pub const FIELDS_EXTENSION: &str = "vti";
/// Extension of a particle snapshot (VTK PolyData, [`particles_name`]).
pub const PARTICLE_SNAPSHOT_EXTENSION: &str = "vtp";

/// The ImageData snapshot of `step`.
pub fn fields_name(step: u64) -> String {
    format!("fields-{step:012}.{FIELDS_EXTENSION}")
}

/// The particle snapshot of `step`.
pub fn particles_name(step: u64) -> String {
    format!("particles-{step:012}.{PARTICLE_SNAPSHOT_EXTENSION}")
}

/// Whether `name` (an output's file name) is a file of the field snapshots: a field or
/// particle snapshot, or their time series [`PVD_NAME`].
pub fn is_snapshot_output(name: &str) -> bool {
    name == PVD_NAME
        || name
            .rsplit_once('.')
            .is_some_and(|(_, ext)| ext == FIELDS_EXTENSION || ext == PARTICLE_SNAPSHOT_EXTENSION)
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunError + '_ {
    move |source| RunError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One array of an XML file with appended raw data.
enum Values<'a> {
    F64(&'a [f64]),
    U8(&'a [u8]),
    I64(&'a [i64]),
}

impl Values<'_> {
    fn vtk_type(&self) -> &'static str {
        match self {
            Values::F64(_) => "Float64",
            Values::U8(_) => "UInt8",
            Values::I64(_) => "Int64",
        }
    }

    fn byte_len(&self) -> usize {
        match self {
            Values::F64(v) => 8 * v.len(),
            Values::U8(v) => v.len(),
            Values::I64(v) => 8 * v.len(),
        }
    }

    fn write_le(&self, w: &mut impl Write) -> std::io::Result<()> {
        match self {
            Values::F64(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes())),
            Values::U8(v) => w.write_all(v),
            Values::I64(v) => v.iter().try_for_each(|x| w.write_all(&x.to_le_bytes())),
        }
    }
}

/// A named array with its number of components.
struct Array<'a> {
    name: &'a str,
    components: usize,
    values: Values<'a>,
}

/// Writes the `<DataArray …/>` lines of `arrays` (offsets continuing from `*offset`) into
/// `xml`.
fn declare(xml: &mut String, indent: &str, arrays: &[Array<'_>], offset: &mut usize) {
    for a in arrays {
        xml.push_str(&format!(
            "{indent}<DataArray type=\"{}\" Name=\"{}\" NumberOfComponents=\"{}\" format=\"appended\" offset=\"{}\"/>\n",
            a.values.vtk_type(),
            a.name,
            a.components,
            offset
        ));
        *offset += 8 + a.values.byte_len();
    }
}

/// Writes `xml` then the appended blocks of `arrays` (in declaration order) to `path`, through
/// a temporary file renamed into place.
fn write_xml(path: &Path, xml: &str, arrays: &[&Array<'_>]) -> Result<(), RunError> {
    let tmp = path.with_extension("tmp");
    let body = || -> std::io::Result<()> {
        let mut w = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(&tmp)?);
        w.write_all(xml.as_bytes())?;
        w.write_all(b"  <AppendedData encoding=\"raw\">\n   _")?;
        for a in arrays {
            w.write_all(&(a.values.byte_len() as u64).to_le_bytes())?;
            a.values.write_le(&mut w)?;
        }
        w.write_all(b"\n  </AppendedData>\n</VTKFile>\n")?;
        w.flush()
    };
    body().map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

fn time_field_data(t: f64, step: u64) -> String {
    format!(
        "    <FieldData>\n      <DataArray type=\"Float64\" Name=\"TIME\" NumberOfTuples=\"1\" format=\"ascii\">{}</DataArray>\n      <DataArray type=\"Int64\" Name=\"STEP\" NumberOfTuples=\"1\" format=\"ascii\">{step}</DataArray>\n    </FieldData>\n",
        fmt_float(t)
    )
}

/// The cell data of a snapshot in VTK's order (x fastest, then y, then z), from
/// [`CellFields`]' `(j · nz + k) · nx + i` (the solver's fields without their plane padding).
fn to_vtk_order<T: Copy + Default>(grid: &shearflow_solver::Grid, values: &[T]) -> Vec<T> {
    let (nx, ny, nz) = (grid.nx, grid.ny, grid.nz);
    let mut out = vec![T::default(); values.len()];
    for k in 0..nz {
        for j in 0..ny {
            let dst = (k * ny + j) * nx;
            let src = (j * nz + k) * nx;
            out[dst..dst + nx].copy_from_slice(&values[src..src + nx]);
        }
    }
    out
}

/// Writes the ImageData snapshot of the model's current state into `dir`.
fn write_image(dir: &Path, model: &Model, fields: &CellFields) -> Result<PathBuf, RunError> {
    let grid = model.grid();
    let step = model.state().step;
    let n = grid.cells();
    let vtk = |v: &[f64]| to_vtk_order(grid, v);
    let (u, v, w) = (vtk(&fields.u), vtk(&fields.v), vtk(&fields.w));
    let mut velocity = Vec::with_capacity(3 * n);
    for q in 0..n {
        velocity.extend_from_slice(&[u[q], v[q], w[q]]);
    }
    let p = vtk(&fields.p);
    let b: Option<Vec<Vec<f64>>> = fields
        .b
        .as_ref()
        .map(|b| b.iter().map(|c| vtk(c)).collect());
    let lmin = fields.min_eig_b.as_deref().map(vtk);
    let particle = fields.particle.as_deref().map(|x| to_vtk_order(grid, x));
    const B_NAMES: [&str; 6] = ["B_xx", "B_yy", "B_zz", "B_xy", "B_xz", "B_yz"];
    let mut arrays = vec![
        Array {
            name: "velocity",
            components: 3,
            values: Values::F64(&velocity),
        },
        Array {
            name: "p",
            components: 1,
            values: Values::F64(&p),
        },
    ];
    if let Some(b) = &b {
        for (name, c) in B_NAMES.iter().zip(b) {
            arrays.push(Array {
                name,
                components: 1,
                values: Values::F64(c),
            });
        }
    }
    if let Some(l) = &lmin {
        arrays.push(Array {
            name: "min_eig_B",
            components: 1,
            values: Values::F64(l),
        });
    }
    if let Some(x) = &particle {
        arrays.push(Array {
            name: "particle",
            components: 1,
            values: Values::U8(x),
        });
    }
    let (nx, ny, nz, h) = (grid.nx, grid.ny, grid.nz, grid.h);
    let extent = format!("0 {nx} 0 {ny} 0 {nz}");
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n",
    );
    xml.push_str(&format!(
        "  <ImageData WholeExtent=\"{extent}\" Origin=\"0 {} 0\" Spacing=\"{} {} {}\">\n",
        fmt_float(-0.5 * grid.ly()),
        fmt_float(h),
        fmt_float(h),
        fmt_float(h)
    ));
    xml.push_str(&time_field_data(model.time(), step));
    xml.push_str(&format!(
        "    <Piece Extent=\"{extent}\">\n      <CellData Scalars=\"p\" Vectors=\"velocity\">\n"
    ));
    let mut offset = 0;
    declare(&mut xml, "        ", &arrays, &mut offset);
    xml.push_str("      </CellData>\n    </Piece>\n  </ImageData>\n");
    let path = dir.join(fields_name(step));
    write_xml(&path, &xml, &arrays.iter().collect::<Vec<_>>())?;
    Ok(path)
}

/// Writes the PolyData snapshot of the particles into `dir`.
fn write_particles(
    dir: &Path,
    model: &Model,
    samples: &[ParticleSample],
) -> Result<PathBuf, RunError> {
    let step = model.state().step;
    let shapes = model.particle_shapes().unwrap_or_default();
    let flat = |f: &dyn Fn(&ParticleSample) -> [f64; 3]| -> Vec<f64> {
        samples.iter().flat_map(f).collect()
    };
    let points = flat(&|p| p.position);
    let axis = flat(&|p| p.axis);
    let velocity = flat(&|p| p.velocity);
    let omega = flat(&|p| p.omega);
    let semi: Vec<f64> = shapes.iter().flat_map(|s| [s.a, s.b, s.b]).collect();
    let count = samples.len() as i64;
    let connectivity: Vec<i64> = (0..count).collect();
    let offsets: Vec<i64> = (1..=count).collect();
    let ids: Vec<i64> = (0..count).collect();
    let point_data = [
        Array {
            name: "id",
            components: 1,
            values: Values::I64(&ids),
        },
        Array {
            name: "axis",
            components: 3,
            values: Values::F64(&axis),
        },
        Array {
            name: "semi_axes",
            components: 3,
            values: Values::F64(&semi),
        },
        Array {
            name: "velocity",
            components: 3,
            values: Values::F64(&velocity),
        },
        Array {
            name: "angular_velocity",
            components: 3,
            values: Values::F64(&omega),
        },
    ];
    let points_array = [Array {
        name: "centre",
        components: 3,
        values: Values::F64(&points),
    }];
    let verts = [
        Array {
            name: "connectivity",
            components: 1,
            values: Values::I64(&connectivity),
        },
        Array {
            name: "offsets",
            components: 1,
            values: Values::I64(&offsets),
        },
    ];
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"PolyData\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n  <PolyData>\n",
    );
    xml.push_str(&time_field_data(model.time(), step));
    xml.push_str(&format!(
        "    <Piece NumberOfPoints=\"{count}\" NumberOfVerts=\"{count}\" NumberOfLines=\"0\" NumberOfStrips=\"0\" NumberOfPolys=\"0\">\n      <PointData Scalars=\"id\" Vectors=\"axis\">\n"
    ));
    let mut offset = 0;
    declare(&mut xml, "        ", &point_data, &mut offset);
    xml.push_str("      </PointData>\n      <Points>\n");
    declare(&mut xml, "        ", &points_array, &mut offset);
    xml.push_str("      </Points>\n      <Verts>\n");
    declare(&mut xml, "        ", &verts, &mut offset);
    xml.push_str("      </Verts>\n    </Piece>\n  </PolyData>\n");
    let path = dir.join(particles_name(step));
    let all: Vec<&Array<'_>> = point_data
        .iter()
        .chain(&points_array)
        .chain(&verts)
        .collect();
    write_xml(&path, &xml, &all)?;
    Ok(path)
}

/// Writes `fields.pvd`: every snapshot of `schedule` up to `step`.
fn write_pvd(
    dir: &Path,
    schedule: &Schedule,
    step: u64,
    with_particles: bool,
) -> Result<PathBuf, RunError> {
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"1.0\" byte_order=\"LittleEndian\">\n  <Collection>\n",
    );
    for s in schedule.steps().take_while(|&s| s <= step) {
        let t = fmt_time(s as f64 * schedule.dt);
        xml.push_str(&format!(
            "    <DataSet timestep=\"{t}\" group=\"\" part=\"0\" file=\"{}\"/>\n",
            fields_name(s)
        ));
        if with_particles {
            xml.push_str(&format!(
                "    <DataSet timestep=\"{t}\" group=\"\" part=\"1\" file=\"{}\"/>\n",
                particles_name(s)
            ));
        }
    }
    xml.push_str("  </Collection>\n</VTKFile>\n");
    let path = dir.join(PVD_NAME);
    let tmp = dir.join(format!("{PVD_NAME}.tmp"));
    std::fs::write(&tmp, xml).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
    Ok(path)
}

/// Writes the snapshot of the model's current step into `OUT/fields/` and rewrites the
/// `.pvd`. Returns the files written, the `.pvd` last.
pub(crate) fn write_snapshot(
    out: &Path,
    schedule: &Schedule,
    model: &Model,
) -> Result<Vec<PathBuf>, RunError> {
    let dir = out.join(FIELDS_DIR);
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    let mut written = vec![write_image(&dir, model, &model.cell_fields())?];
    let samples = model.particle_samples();
    if !samples.is_empty() {
        written.push(write_particles(&dir, model, &samples)?);
    }
    written.push(write_pvd(
        &dir,
        schedule,
        model.state().step,
        !samples.is_empty(),
    )?);
    Ok(written)
}

/// Bytes of one snapshot on `model`'s grid (the ImageData file; the particles' file is small).
pub fn snapshot_bytes(cells: u64, polymer: bool, particles: bool) -> u64 {
    let f64_arrays = 4 + if polymer { 7 } else { 0 };
    let blocks = 2 + if polymer { 7 } else { 0 } + u64::from(particles);
    cells * (8 * f64_arrays + u64::from(particles)) + 8 * blocks + 2048
}

/// The `profiles.csv` rows of one profile time.
pub(crate) fn profile_rows(t: f64, p: &Profiles) -> String {
    let mut out = String::new();
    let t = fmt_time(t);
    for j in 0..p.y.len() {
        out.push_str(&t);
        let cols = [
            p.y[j],
            p.u[j],
            p.b[0][j],
            p.b[1][j],
            p.b[2][j],
            p.b[3][j],
            p.b[4][j],
            p.b[5][j],
            p.tau_p_xy[j],
            p.tau_xy[j],
        ];
        for c in cols {
            out.push(',');
            out.push_str(&fmt_float(c));
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_snapshot_outputs_are_told_from_the_others_by_their_names() {
        for name in [fields_name(12), particles_name(0), PVD_NAME.to_owned()] {
            assert!(is_snapshot_output(&name), "{name}");
        }
        for name in [
            SERIES_NAME,
            PARTICLES_NAME,
            PROFILES_NAME,
            PROVENANCE_NAME,
            "ckpt-000000000010.sfck",
            "vti",
        ] {
            assert!(!is_snapshot_output(name), "{name}");
        }
    }
}
