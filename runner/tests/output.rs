//! `[output]`: field snapshots (VTK XML) and `profiles.csv`. The snapshot of a step holds the
//! solver's cell-centred fields bit for bit, in VTK's order; the files and the profiles of a
//! run stopped and resumed (in its own directory, or in a fresh one as a service worker does)
//! are byte-identical to those of a run never stopped. The Python `vtk` readers check the same
//! files in CI (.ci/fields.sh).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use shearflow_api::Case;
use shearflow_runner::{
    CHECKPOINT_DIR, CheckpointPolicy, FIELDS_DIR, PROFILES_HEADER, PVD_NAME, Provenance, Resources,
    RunOptions, RunPlan, fields_name, particles_name, plan, restore_checkpoint, run,
};

/// Giesekus from rest on 16³ cells with a free spheroid, dt = 0.004, 25 steps; a snapshot every
/// 3 steps (and the last), profiles every 10.
fn plan_with_output() -> RunPlan {
    let toml = r#"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = 1
alpha = 0.2
eta_r = 0.091
[initial]
flow = "rest"
[numerics]
cells = 16
dt = 0.004
[run]
t_end = 0.1
sample_every = 0.02
[output]
fields_every = 0.012
profiles_every = 0.04
[[particles]]
a = 0.25
b = 0.125
position = [0.5, 0.1, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "free"
"#;
    let case = Case::from_toml_str(toml).unwrap();
    let plan = plan(&case.validate().unwrap(), &Resources::detect()).unwrap();
    assert_eq!(plan.total_steps, 25);
    plan
}

fn run_to(
    plan: &RunPlan,
    out: &Path,
    resume_from: Option<PathBuf>,
    stop_at: Option<u64>,
) -> Vec<Vec<PathBuf>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let mut snapshots = Vec::new();
    let opts = RunOptions {
        stop,
        on_step: Box::new(move |step, _| {
            if Some(step) == stop_at {
                flag.store(true, Ordering::Relaxed);
            }
        }),
        checkpoint: Some(CheckpointPolicy {
            every_steps: 3,
            keep: 10,
        }),
        resume_from,
        on_fields: Box::new(|files| snapshots.push(files.to_vec())),
        ..RunOptions::default()
    };
    run(plan, out, opts).unwrap();
    snapshots
}

/// Every output file of a run directory but the checkpoints and the provenance, by name.
fn files(out: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut all = BTreeMap::new();
    for name in ["series.csv", "particles.csv", "profiles.csv"] {
        all.insert(name.to_string(), std::fs::read(out.join(name)).unwrap());
    }
    for e in std::fs::read_dir(out.join(FIELDS_DIR)).unwrap() {
        let e = e.unwrap();
        let name = format!("{FIELDS_DIR}/{}", e.file_name().to_string_lossy());
        all.insert(name, std::fs::read(e.path()).unwrap());
    }
    all
}

/// The appended block of array `name` of a VTK XML file with raw appended data.
fn appended(file: &[u8], name: &str) -> Vec<u8> {
    let text = String::from_utf8_lossy(file);
    let tag = format!("Name=\"{name}\"");
    let at = text.find(&tag).unwrap_or_else(|| panic!("no array {name}"));
    let rest = &text[at..];
    let off: usize = rest[rest.find("offset=\"").unwrap() + 8..]
        .split('"')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let start = file.windows(4).position(|w| w == b"   _").unwrap() + 4 + off;
    let len = u64::from_le_bytes(file[start..start + 8].try_into().unwrap()) as usize;
    file[start + 8..start + 8 + len].to_vec()
}

fn f64s(bytes: &[u8]) -> Vec<f64> {
    bytes
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn snapshots_and_profiles_are_written_on_their_schedule_and_listed_in_the_provenance() {
    let plan = plan_with_output();
    let dir = tempfile::tempdir().unwrap();
    let snapshots = run_to(&plan, dir.path(), None, None);
    let steps = [0u64, 3, 6, 9, 12, 15, 18, 21, 24, 25];
    assert_eq!(snapshots.len(), steps.len());
    for (files, step) in snapshots.iter().zip(steps) {
        let names: Vec<String> = files
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            [
                fields_name(step),
                particles_name(step),
                PVD_NAME.to_string()
            ]
        );
    }
    let pvd = std::fs::read_to_string(dir.path().join(FIELDS_DIR).join(PVD_NAME)).unwrap();
    assert_eq!(pvd.matches("<DataSet ").count(), 2 * steps.len());
    assert!(
        pvd.contains("timestep=\"0.1\" group=\"\" part=\"0\" file=\"fields-000000000025.vti\"")
    );
    let profiles = std::fs::read_to_string(dir.path().join("profiles.csv")).unwrap();
    let mut lines = profiles.lines();
    assert_eq!(lines.next(), Some(PROFILES_HEADER));
    let times: Vec<&str> = lines.map(|l| l.split(',').next().unwrap()).collect();
    // profiles at steps 0, 10, 20 and the last, 16 planes each
    assert_eq!(times.len(), 4 * 16);
    for (b, t) in ["0", "0.04", "0.08", "0.1"].iter().enumerate() {
        assert!(
            times[16 * b..16 * (b + 1)].iter().all(|x| x == t),
            "block {b}"
        );
    }
    let prov: Provenance =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("provenance.json")).unwrap())
            .unwrap();
    for name in files(dir.path()).keys() {
        assert!(prov.outputs.contains_key(name), "{name} in the provenance");
    }
}

#[test]
fn a_snapshot_holds_the_cell_centred_fields_bit_for_bit_in_vtk_order() {
    let plan = plan_with_output();
    let dir = tempfile::tempdir().unwrap();
    run_to(&plan, dir.path(), None, None);
    let ckpt = dir
        .path()
        .join(CHECKPOINT_DIR)
        .join("ckpt-000000000024.sfck");
    let model = restore_checkpoint(&ckpt, &plan).unwrap().model;
    let cells = model.cell_fields();
    let file = std::fs::read(dir.path().join(FIELDS_DIR).join(fields_name(24))).unwrap();
    let g = *model.grid();
    let vtk = |i: usize, j: usize, k: usize| (k * g.ny + j) * g.nx + i;
    let velocity = f64s(&appended(&file, "velocity"));
    let p = f64s(&appended(&file, "p"));
    let bxy = f64s(&appended(&file, "B_xy"));
    let lmin = f64s(&appended(&file, "min_eig_B"));
    let inside = appended(&file, "particle");
    let (b, l, part) = (
        cells.b.as_ref().unwrap(),
        cells.min_eig_b.as_ref().unwrap(),
        cells.particle.as_ref().unwrap(),
    );
    for j in 0..g.ny {
        for k in 0..g.nz {
            for i in 0..g.nx {
                let (s, v) = (g.idx(i, j, k), vtk(i, j, k));
                assert_eq!(velocity[3 * v].to_bits(), cells.u[s].to_bits());
                assert_eq!(velocity[3 * v + 1].to_bits(), cells.v[s].to_bits());
                assert_eq!(velocity[3 * v + 2].to_bits(), cells.w[s].to_bits());
                assert_eq!(p[v].to_bits(), cells.p[s].to_bits());
                assert_eq!(bxy[v].to_bits(), b[3][s].to_bits());
                assert_eq!(lmin[v].to_bits(), l[s].to_bits());
                assert_eq!(inside[v], part[s]);
            }
        }
    }
    // the flow has started: the arrays are not trivially zero
    assert!(velocity.iter().any(|x| *x != 0.0) && bxy.iter().any(|x| *x != 0.0));
    assert!(inside.contains(&1) && inside.contains(&0));
}

#[test]
fn snapshots_and_profiles_resume_byte_identically_in_place_and_in_a_fresh_directory() {
    let plan = plan_with_output();
    let whole = tempfile::tempdir().unwrap();
    run_to(&plan, whole.path(), None, None);
    let reference = files(whole.path());

    // stopped after step 13 (checkpoint of step 12), resumed in the same directory
    let same = tempfile::tempdir().unwrap();
    run_to(&plan, same.path(), None, Some(13));
    let ckpt = same
        .path()
        .join(CHECKPOINT_DIR)
        .join("ckpt-000000000012.sfck");
    let copy = tempfile::tempdir().unwrap();
    let carried = copy.path().join("ckpt-000000000012.sfck");
    std::fs::copy(&ckpt, &carried).unwrap();
    run_to(&plan, same.path(), Some(ckpt), None);
    assert_eq!(files(same.path()), reference);

    // resumed from the checkpoint alone in a fresh directory (a service worker): profiles.csv
    // comes whole from the checkpoint; the snapshots after it are written again, identical
    let fresh = tempfile::tempdir().unwrap();
    run_to(&plan, fresh.path(), Some(carried), None);
    let resumed = files(fresh.path());
    for (name, bytes) in &resumed {
        assert_eq!(Some(bytes), reference.get(name), "{name}");
    }
    for step in [15u64, 18, 21, 24, 25] {
        assert!(resumed.contains_key(&format!("{FIELDS_DIR}/{}", fields_name(step))));
    }
    assert!(!resumed.contains_key(&format!("{FIELDS_DIR}/{}", fields_name(12))));
}
