//! The estimate of a run before it starts: wall time on a calibrated machine, steps, memory,
//! checkpoint disk use and the expected error class, from the plan alone (nothing is
//! allocated). One pure function, [`estimate`], used by `shearflow estimate`, `validate`,
//! `run`, the service's `POST /v1/estimates` and every run's `provenance.json`.
//!
//! The wall time is the calibration's per-cell costs (`shearflow bench --calibrate`)
//! interpolated to the case's grid:
//!
//! ```text
//! wall = cells · setup + steps · (cells · step + Σ particle(nodes))
//!      + (samples + steps / 100) · cells · sample + checkpoints · file bytes / write speed
//! ```
//!
//! `step`, `sample` and `setup` are the calibration's ns per cell of the case's fluid model
//! (for `fluid.formulation = "log"`, its log points: the log form costs several times the
//! conformation form's step, docs/performance.md), each linear in ln(cells) between the
//! calibrated grids and held at the nearest one outside them; `particle(nodes)` the extra ns per step of the particles, `a + b · nodes` fitted by
//! least squares to the calibrated particle (its cost per step against its node count on each
//! grid, both a and b at least 0); `steps / 100` counts the health checks between samples (at
//! most the cost of a sample each).

use shearflow_api::{ResolvedCase, ResolvedFluid};
use shearflow_protocol::{Calibration, CalibrationPoint, ErrorClass, Estimate, EstimateBasis};

use crate::checkpoint::CheckpointPolicy;
use crate::output::PROFILES_HEADER;
use crate::plan::RunPlan;
use crate::provenance::{BuildInfo, HostInfo};
use crate::run::{PARTICLE_COLUMNS, PARTICLES_HEADER, SERIES_HEADER};

/// Steps between health checks when samples are further apart (as in the time loop).
const HEALTH_EVERY: u64 = 100;

/// Characters of a float in `series.csv` at most (`-1.2345678901234567e-308`), with its comma.
const FLOAT_CHARS: u64 = 25;

/// Cells across the gap from which a fluid-only case is `resolved`: the smallest grid of the
/// start-up convergence study (docs/verification.md).
pub const FLUID_RESOLVED_CELLS: u32 = 16;

/// Cells per semi-minor axis from which a particle is `resolved` (b = 3 h: the Jeffery
/// period within 1.6 %, docs/verification.md); below [`COARSE_CELLS_PER_SEMI_MINOR_AXIS`] it
/// is `unresolved`.
pub const RESOLVED_CELLS_PER_SEMI_MINOR_AXIS: f64 = 3.0;

/// Cells per semi-minor axis below which a particle's orientation dynamics is qualitatively
/// wrong (the plan's resolution warning).
pub const COARSE_CELLS_PER_SEMI_MINOR_AXIS: f64 = 2.0;

/// The calibration name of a case's fluid model.
pub fn model_name(case: &ResolvedCase) -> &'static str {
    match case.fluid {
        ResolvedFluid::Newtonian => "newtonian",
        ResolvedFluid::OldroydB { .. } => "oldroyd-b",
        ResolvedFluid::Giesekus { .. } => "giesekus",
    }
}

/// The estimate of `plan` with `checkpoints` (`None`: the run writes none) on the machine of
/// `calibration` (`None`: no wall time). The basis names the calibration as `given`; callers
/// that know more (a worker's id, staleness) fill it in.
pub fn estimate(
    plan: &RunPlan,
    checkpoints: Option<CheckpointPolicy>,
    calibration: Option<&Calibration>,
) -> Estimate {
    let (count, kept, file_bytes) = checkpoint_use(plan, checkpoints);
    let (error_class, error_notes) = error_class(plan);
    Estimate {
        wall_seconds: calibration.and_then(|c| wall_seconds(plan, count, file_bytes, c)),
        steps: plan.total_steps,
        samples: plan.samples,
        cells: plan.model.grid.cells() as u64,
        memory_bytes: plan.memory_bytes(),
        checkpoints: count,
        checkpoints_kept: kept,
        checkpoint_file_bytes: file_bytes,
        checkpoint_bytes: file_bytes * kept,
        error_class,
        error_notes,
        basis: calibration.map(|c| EstimateBasis {
            source: "given".into(),
            worker_id: None,
            cpu_model: c.cpu_model.clone(),
            threads: c.threads,
            measured_at: c.measured_at.clone(),
            stale: Vec::new(),
        }),
    }
}

/// Why `calibration` may not describe this machine and this build (one line per
/// difference; empty: fresh).
pub fn stale_here(calibration: &Calibration) -> Vec<String> {
    let build = BuildInfo::current();
    let host = HostInfo::current();
    calibration.stale_for(
        &build.version,
        &host.cpu_model,
        host.logical_cpus as u32,
        &host.simd,
    )
}

/// Checkpoints written, kept at a time, and the bytes of the largest file.
fn checkpoint_use(plan: &RunPlan, policy: Option<CheckpointPolicy>) -> (u64, u64, u64) {
    let Some(p) = policy else {
        return (0, 0, 0);
    };
    let every = p.every_steps.max(1);
    // written after each step that is a multiple of `every`, before the last one
    let count = plan.total_steps.saturating_sub(1) / every;
    let kept = count.min(p.keep.max(1) as u64);
    (count, kept, checkpoint_file_bytes(plan))
}

/// Bytes of a checkpoint file of `plan` holding every output to `t_end` (an upper bound of
/// each one's: the embedded CSV rows are counted at their longest).
pub fn checkpoint_file_bytes(plan: &RunPlan) -> u64 {
    let particles = plan.scene.particles.len() as u64;
    let samples = plan.samples;
    // framing: preamble 16, header (hash length, hash, step, t, payload length), trailer 32
    let mut bytes = 16 + (4 + plan.case_hash.len() as u64 + 24) + 32;
    // payload: samples written, series.csv, flags
    let mut series_row = 2 * FLOAT_CHARS + 4 * FLOAT_CHARS;
    let mut series_header = SERIES_HEADER.len() as u64 + 1;
    if particles > 0 {
        series_row += 4 * FLOAT_CHARS;
        series_header += PARTICLE_COLUMNS.len() as u64 + 1;
    }
    bytes += 8 + 8 + series_header + samples * series_row + 1;
    if particles > 0 {
        bytes += 8 + PARTICLES_HEADER.len() as u64 + 1 + samples * particles * 14 * FLOAT_CHARS;
    }
    if let Some(s) = plan.profiles_schedule() {
        let columns = PROFILES_HEADER.split(',').count() as u64;
        bytes += 8
            + PROFILES_HEADER.len() as u64
            + 1
            + s.count() * plan.model.grid.ny as u64 * columns * FLOAT_CHARS;
    }
    bytes
        + shearflow_solver::encoded_state_len_of(
            &plan.model.grid,
            plan.model.fluid.polymer.is_some(),
            &plan.solver.particle_nodes,
        )
}

/// The calibration points of `model`, by grid; where it has none, those of the nearest
/// model measured (Oldroyd-B and Giesekus stand for each other, then any).
fn points_for<'a>(calibration: &'a Calibration, model: &str) -> Vec<&'a CalibrationPoint> {
    points_among(&calibration.points, model)
}

/// [`points_for`] among `points`.
fn points_among<'a>(points: &'a [CalibrationPoint], model: &str) -> Vec<&'a CalibrationPoint> {
    let of = |m: &str| -> Vec<&CalibrationPoint> {
        let mut ps: Vec<_> = points.iter().filter(|p| p.model == m).collect();
        ps.sort_by_key(|p| p.cells);
        ps
    };
    let fallbacks: &[&str] = match model {
        "oldroyd-b" => &["oldroyd-b", "giesekus", "newtonian"],
        "giesekus" => &["giesekus", "oldroyd-b", "newtonian"],
        _ => &["newtonian", "oldroyd-b", "giesekus"],
    };
    fallbacks
        .iter()
        .map(|m| of(m))
        .find(|ps| !ps.is_empty())
        .unwrap_or_default()
}

/// `f` of the points (sorted by grid) at `cells`: linear in ln(cells) between the two grids
/// around it, the nearest grid's value outside them; `None` where no point has it.
fn interpolate(
    points: &[&CalibrationPoint],
    cells: f64,
    f: impl Fn(&CalibrationPoint) -> Option<f64>,
) -> Option<f64> {
    let known: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| f(p).map(|y| ((f64::from(p.cells).powi(3)).ln(), y)))
        .collect();
    let x = cells.max(1.0).ln();
    let (first, last) = (known.first()?, known.last()?);
    if x <= first.0 {
        return Some(first.1);
    }
    if x >= last.0 {
        return Some(last.1);
    }
    known.windows(2).find_map(|w| {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        (x >= x0 && x <= x1).then(|| {
            if x1 > x0 {
                y0 + (y1 - y0) * (x - x0) / (x1 - x0)
            } else {
                y0
            }
        })
    })
}

/// `(a, b)` of a particle's extra ns per step `a + b · nodes`: least squares over the points
/// with a particle, both at least 0 (one point, or a fit that would make one negative: the
/// best fit with that one at 0).
fn particle_fit(points: &[&CalibrationPoint]) -> (f64, f64) {
    let data: Vec<(f64, f64)> = points
        .iter()
        .filter_map(|p| Some((f64::from(p.particle_nodes?), p.particle_ns_per_step?)))
        .collect();
    let n = data.len() as f64;
    let (sx, sy) = data
        .iter()
        .fold((0.0, 0.0), |(sx, sy), (x, y)| (sx + x, sy + y));
    let (sxx, sxy) = data
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x * x, b + x * y));
    let proportional = || (0.0, if sxx > 0.0 { sxy / sxx } else { 0.0 });
    if data.len() < 2 {
        return proportional();
    }
    let det = n * sxx - sx * sx;
    if det <= 0.0 {
        return (sy / n, 0.0);
    }
    let b = (n * sxy - sx * sy) / det;
    let a = (sy - b * sx) / n;
    if b < 0.0 {
        (sy / n, 0.0)
    } else if a < 0.0 {
        proportional()
    } else {
        (a, b)
    }
}

/// Whether the plan solves for log B (a viscoelastic fluid and `fluid.formulation = "log"`).
fn uses_log(plan: &RunPlan) -> bool {
    plan.model.fluid.polymer.is_some()
        && plan.model.formulation == shearflow_solver::Formulation::Log
}

/// Wall seconds of the run on the calibrated machine (formula in the module documentation).
fn wall_seconds(
    plan: &RunPlan,
    checkpoints: u64,
    file_bytes: u64,
    calibration: &Calibration,
) -> Option<f64> {
    let points = points_for(calibration, model_name(&plan.case));
    // the fluid's costs: the log form's own where the case uses it and they were measured
    // (the Newtonian model has no log points: its formulation is always the conformation's)
    let log = uses_log(plan)
        .then(|| points_among(&calibration.log_points, model_name(&plan.case)))
        .filter(|ps| !ps.is_empty());
    let fluid = log.as_ref().unwrap_or(&points);
    let cells = plan.model.grid.cells() as f64;
    let step = interpolate(fluid, cells, |p| Some(p.ns_per_cell_step))?;
    let sample = interpolate(fluid, cells, |p| Some(p.sample_ns_per_cell))?;
    let setup = interpolate(fluid, cells, |p| Some(p.setup_ns_per_cell))?;
    let particles = if plan.solver.particle_nodes.is_empty() {
        0.0
    } else {
        let (a, b) = particle_fit(&points);
        plan.solver
            .particle_nodes
            .iter()
            .map(|&n| a + b * n as f64)
            .sum()
    };
    let steps = plan.total_steps as f64;
    let samples = plan.samples as f64 + (plan.total_steps / HEALTH_EVERY) as f64;
    let ns = cells * setup + steps * (cells * step + particles) + samples * cells * sample;
    let write = checkpoints as f64 * file_bytes as f64 / calibration.checkpoint_bytes_per_second;
    Some(ns * 1e-9 + write)
}

/// The expected error class of a plan and the reasons for it (docs/case-format.md, "Error
/// classes"), worst first.
pub fn error_class(plan: &RunPlan) -> (ErrorClass, Vec<String>) {
    let case = &plan.case;
    // the reasons that lower the class, then the measurements behind a good one
    let mut lowered: Vec<(ErrorClass, String)> = Vec::new();
    let mut fine = Vec::new();
    let sizes = plan.semi_minor_axes();
    for (at, b) in &sizes {
        let across = b / case.h;
        if across < COARSE_CELLS_PER_SEMI_MINOR_AXIS {
            lowered.push((
                ErrorClass::Unresolved,
                format!(
                    "{at}: b = {across:.2} h, under {COARSE_CELLS_PER_SEMI_MINOR_AXIS} cells: orientation dynamics qualitatively wrong (b = 1.33 h locks the Fig. 3 cases into lattice orientations, docs/validation.md; b = 1.67 h makes the Jeffery period 16 % short, docs/verification.md)"
                ),
            ));
        } else if across < RESOLVED_CELLS_PER_SEMI_MINOR_AXIS {
            lowered.push((
                ErrorClass::Coarse,
                format!(
                    "{at}: b = {across:.2} h, {COARSE_CELLS_PER_SEMI_MINOR_AXIS} to {RESOLVED_CELLS_PER_SEMI_MINOR_AXIS} cells: Jeffery period 3 to 15 % short at b = 2 to 2.67 h (docs/verification.md)"
                ),
            ));
        } else {
            fine.push(format!(
                "{at}: b = {across:.2} h, at least {RESOLVED_CELLS_PER_SEMI_MINOR_AXIS} cells: Jeffery period within 1.6 % at b = 3 h (docs/verification.md)"
            ));
        }
    }
    if sizes.is_empty() {
        if case.ny < FLUID_RESOLVED_CELLS {
            lowered.push((
                ErrorClass::Coarse,
                format!(
                    "/numerics/cells: {} cells across the gap, under {FLUID_RESOLVED_CELLS}: start-up transients not measured this coarse (docs/verification.md)",
                    case.ny
                ),
            ));
        } else {
            fine.push(format!(
                "/numerics/cells: {} cells across the gap: Newtonian start-up error {:.1e} (second order, 3.5e-4 at 16 cells, docs/verification.md)",
                case.ny,
                3.528e-4 * (16.0 / f64::from(case.ny)).powi(2)
            ));
        }
    }
    for w in &plan.warnings {
        lowered.push((ErrorClass::Coarse, w.to_string()));
    }
    lowered.sort_by_key(|(c, _)| std::cmp::Reverse(rank(*c)));
    let class = lowered.first().map_or(ErrorClass::Resolved, |(c, _)| *c);
    let notes = lowered.into_iter().map(|(_, n)| n).chain(fine).collect();
    (class, notes)
}

fn rank(c: ErrorClass) -> u8 {
    match c {
        ErrorClass::Resolved => 0,
        ErrorClass::Coarse => 1,
        ErrorClass::Unresolved => 2,
    }
}

/// The lines an estimate prints (`shearflow estimate`, `validate`, `submit`, `run`).
pub fn describe(e: &Estimate) -> String {
    let mib = |b: u64| b as f64 / 1048576.0;
    let mut s = String::from("estimate:\n");
    match (&e.wall_seconds, &e.basis) {
        (Some(w), Some(b)) => {
            s += &format!(
                "  wall time: {} on {} ({} thread(s), calibrated {}{})\n",
                duration(*w),
                b.cpu_model,
                b.threads,
                b.measured_at,
                b.worker_id
                    .as_ref()
                    .map_or(String::new(), |id| format!(", worker {id}"))
            );
            for why in &b.stale {
                s += &format!("    stale calibration: {why}\n");
            }
        }
        _ => s += "  wall time: unknown (no calibration: run `shearflow bench --calibrate`)\n",
    }
    s += &format!(
        "  steps: {}; samples: {}; memory: {:.1} MiB\n",
        e.steps,
        e.samples,
        mib(e.memory_bytes)
    );
    s += &format!(
        "  checkpoints: {} written, {} kept, {:.1} MiB each, {:.1} MiB on disk at most\n",
        e.checkpoints,
        e.checkpoints_kept,
        mib(e.checkpoint_file_bytes),
        mib(e.checkpoint_bytes)
    );
    s += &format!("  error class: {}\n", e.error_class.as_str());
    for n in &e.error_notes {
        s += &format!("    {n}\n");
    }
    s
}

/// Seconds as `12.3 s`, `4 min 5 s` or `43 h 2 min`.
fn duration(s: f64) -> String {
    if s < 60.0 {
        format!("{s:.1} s")
    } else if s < 3600.0 {
        format!("{} min {:.0} s", (s / 60.0).floor(), s % 60.0)
    } else {
        format!("{} h {:.0} min", (s / 3600.0).floor(), (s % 3600.0) / 60.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shearflow_protocol::CALIBRATION_FORMAT;

    fn plan_of(json: &str) -> RunPlan {
        let case = shearflow_api::Case::from_json_str(json)
            .unwrap()
            .validate()
            .unwrap();
        crate::plan_portable(&case).unwrap()
    }

    fn giesekus(cells: u32, particle: Option<f64>) -> RunPlan {
        let particle = particle.map_or(String::new(), |b| {
            format!(
                r#","particles":[{{"a":0.25,"b":{b},"position":[0.5,0.0,0.5],"orientation":[0.0,0.31,0.95]}}]"#
            )
        });
        plan_of(&format!(
            r#"{{"flow":{{"re":0.5}},"fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
                "numerics":{{"cells":{cells},"dt":0.001}},"run":{{"t_end":1.0,"sample_every":0.1,"checkpoint_every":0.25}}{particle}}}"#
        ))
    }

    fn calibration() -> Calibration {
        let point = |model: &str, cells, ns| CalibrationPoint {
            model: model.into(),
            cells,
            ns_per_cell_step: ns,
            sample_ns_per_cell: 10.0,
            setup_ns_per_cell: 1000.0,
            particle_nodes: Some(cells * 2),
            particle_ns_per_step: Some(1000.0 + 500.0 * f64::from(cells * 2)),
        };
        Calibration {
            format: CALIBRATION_FORMAT.into(),
            version: "0".into(),
            git_commit: "unknown".into(),
            cpu_model: "test".into(),
            logical_cpus: 2,
            simd: "generic".into(),
            threads: 1,
            measured_at: "2026-12-18T00:00:00Z".into(),
            checkpoint_bytes_per_second: 1e8,
            points: vec![
                point("giesekus", 16, 100.0),
                point("giesekus", 32, 200.0),
                point("newtonian", 16, 50.0),
            ],
            log_points: Vec::new(),
        }
    }

    /// The wall time is the formula of the module documentation, term by term, at a
    /// calibrated grid and between two (linear in ln cells).
    #[test]
    fn the_wall_time_is_the_calibrated_cost_of_every_step_sample_and_checkpoint() {
        let c = calibration();
        let plan = giesekus(16, None);
        let e = estimate(&plan, Some(CheckpointPolicy::from_plan(&plan)), Some(&c));
        assert_eq!((e.steps, e.samples, e.checkpoints), (1000, 11, 3));
        assert_eq!(e.checkpoints_kept, 3);
        assert_eq!(e.checkpoint_bytes, 3 * e.checkpoint_file_bytes);
        let cells = 16.0 * 16.0 * 16.0;
        let want = 1e-9 * (cells * 1000.0 + 1000.0 * cells * 100.0 + (11.0 + 10.0) * cells * 10.0)
            + 3.0 * e.checkpoint_file_bytes as f64 / 1e8;
        let got = e.wall_seconds.unwrap();
        assert!((got - want).abs() < 1e-12 * want, "{got} vs {want}");
        // halfway in ln(cells) between 16³ and 32³: 150 ns per cell and step
        let at = |n: f64| interpolate(&points_for(&c, "giesekus"), n, |p| Some(p.ns_per_cell_step));
        assert!((at(16f64.powi(3) * 8f64.sqrt()).unwrap() - 150.0).abs() < 1e-9);
        assert_eq!(at(8.0 * 8.0 * 8.0), Some(100.0));
        assert_eq!(at(64f64.powi(3)), Some(200.0));
        // Oldroyd-B falls back on Giesekus; without a calibration there is no wall time
        assert_eq!(points_for(&c, "oldroyd-b").len(), 2);
        assert_eq!(estimate(&plan, None, None).wall_seconds, None);
        assert_eq!(estimate(&plan, None, None).checkpoint_bytes, 0);
    }

    /// A log-conformation case takes the step, sample and set-up costs of the log points
    /// (Oldroyd-B falling back on Giesekus's), its particle the conformation points' fit; a
    /// calibration without log points estimates it at the conformation form's cost.
    #[test]
    fn a_log_case_costs_its_log_points() {
        let log_plan = |cells: u32, model: &str, particle: &str| {
            let alpha = if model == "giesekus" {
                r#","alpha":0.2"#
            } else {
                ""
            };
            plan_of(&format!(
                r#"{{"flow":{{"re":0.5}},"fluid":{{"model":"{model}","de":1.0{alpha},"eta_r":0.091,"formulation":"log"}},
                "numerics":{{"cells":{cells},"dt":0.001}},"run":{{"t_end":1.0,"sample_every":0.1}}{particle}}}"#
            ))
        };
        let mut c = calibration();
        let conformation = estimate(&giesekus(16, None), None, Some(&c))
            .wall_seconds
            .unwrap();
        let plan = log_plan(16, "giesekus", "");
        // no log points: the conformation form's cost
        assert_eq!(
            estimate(&plan, None, Some(&c)).wall_seconds,
            Some(conformation)
        );
        let log_point = |cells, ns| CalibrationPoint {
            model: "giesekus".into(),
            cells,
            ns_per_cell_step: ns,
            sample_ns_per_cell: 40.0,
            setup_ns_per_cell: 3000.0,
            particle_nodes: None,
            particle_ns_per_step: None,
        };
        c.log_points = vec![log_point(16, 500.0), log_point(32, 700.0)];
        let cells = 16.0 * 16.0 * 16.0;
        let want = 1e-9 * (cells * 3000.0 + 1000.0 * cells * 500.0 + (11.0 + 10.0) * cells * 40.0);
        for model in ["giesekus", "oldroyd-b"] {
            let got = estimate(&log_plan(16, model, ""), None, Some(&c))
                .wall_seconds
                .unwrap();
            assert!(
                (got - want).abs() < 1e-12 * want,
                "{model}: {got} vs {want}"
            );
        }
        // the conformation form and the Newtonian model keep their own points
        assert_eq!(
            estimate(&giesekus(16, None), None, Some(&c)).wall_seconds,
            Some(conformation)
        );
        // a particle: the log fluid plus the conformation points' particle fit
        let particle = r#","particles":[{"a":0.25,"b":0.125,"position":[0.5,0.0,0.5],"orientation":[0.0,0.31,0.95]}]"#;
        let (with, without) = (
            log_plan(32, "giesekus", particle),
            log_plan(32, "giesekus", ""),
        );
        let nodes: usize = with.solver.particle_nodes.iter().sum();
        let per_step =
            |p: &RunPlan| estimate(p, None, Some(&c)).wall_seconds.unwrap() / p.total_steps as f64;
        let extra = (1000.0 + 500.0 * nodes as f64) * 1e-9;
        let (got, want) = (per_step(&with), per_step(&without) + extra);
        assert!((got - want).abs() < 0.05 * want, "{got} vs {want}");
        // a calibration with log points is checked like its points
        c.log_points[0].ns_per_cell_step = f64::NAN;
        let problems = c.problems("");
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].pointer, "/log_points/0/ns_per_cell_step");
    }

    /// A particle adds its cost to every step: the fitted fixed part and its nodes'.
    #[test]
    fn a_particle_costs_its_nodes() {
        let c = calibration();
        let fluid = giesekus(32, None);
        let with = giesekus(32, Some(0.125));
        let nodes: usize = with.solver.particle_nodes.iter().sum();
        assert!(nodes > 0);
        let (a, b) = (
            estimate(&fluid, None, Some(&c)).wall_seconds.unwrap(),
            estimate(&with, None, Some(&c)).wall_seconds.unwrap(),
        );
        assert_eq!(particle_fit(&points_for(&c, "giesekus")), (1000.0, 500.0));
        let extra = with.total_steps as f64 * (1000.0 + nodes as f64 * 500.0) * 1e-9;
        // the particle plan also takes its own step (the coupling limit), so compare per step
        let per_step = |w: f64, p: &RunPlan| w / p.total_steps as f64;
        let want = per_step(a, &fluid) + extra / with.total_steps as f64;
        let got = per_step(b, &with);
        assert!((got - want).abs() < 0.05 * want, "{got} vs {want}");
    }

    /// The checkpoint size from the plan is at least the size of a checkpoint written at the
    /// end of the run and exceeds it by no more than the embedded rows' slack.
    #[test]
    fn the_checkpoint_size_bounds_the_written_file() {
        let plan = giesekus(8, Some(0.2));
        let dir = tempfile::tempdir().unwrap();
        let opts = crate::RunOptions {
            checkpoint: Some(CheckpointPolicy {
                every_steps: 999,
                keep: 1,
            }),
            ..Default::default()
        };
        crate::run(&plan, dir.path(), opts).unwrap();
        let files = crate::list_checkpoints(&dir.path().join(crate::CHECKPOINT_DIR)).unwrap();
        assert_eq!(files.len(), 1);
        let written = std::fs::metadata(&files[0].1).unwrap().len();
        let estimated = checkpoint_file_bytes(&plan);
        assert!(estimated >= written, "{estimated} < {written}");
        assert!(
            estimated - written < 11 * 24 * FLOAT_CHARS,
            "{estimated} vs {written}"
        );
    }

    /// The class follows the semi-minor axis in cells: under 2 unresolved, 2 to 3 coarse,
    /// 3 or more resolved; a fluid-only case under 16 cells is coarse.
    #[test]
    fn the_error_class_follows_the_resolution() {
        let class = |cells, b| error_class(&giesekus(cells, b)).0;
        assert_eq!(class(32, Some(0.05)), ErrorClass::Unresolved); // 1.6 h
        assert_eq!(class(32, Some(0.07)), ErrorClass::Coarse); // 2.24 h
        assert_eq!(class(32, Some(0.1)), ErrorClass::Resolved); // 3.2 h
        assert_eq!(class(16, None), ErrorClass::Resolved);
        assert_eq!(class(8, None), ErrorClass::Coarse);
        let (c, notes) = error_class(&giesekus(32, Some(0.05)));
        assert_eq!(c, ErrorClass::Unresolved);
        assert!(notes[0].starts_with("/particles/0/b"), "{notes:?}");
    }

    /// Random particles count like explicit ones (they were left out, and a suspension of the
    /// paper's spheroid at 64 cells, b = 2.67 h, was called resolved).
    #[test]
    fn random_particles_set_the_error_class_too() {
        let random = |cells, b| {
            plan_of(&format!(
                r#"{{"flow":{{"re":0.5}},"fluid":{{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091}},
                "numerics":{{"cells":{cells},"dt":0.001}},"run":{{"t_end":1.0,"sample_every":0.1,"checkpoint_every":0.25}},
                "random_particles":{{"count":2,"a":0.2,"b":{b},"seed":1}}}}"#
            ))
        };
        let (c, notes) = error_class(&random(32, 0.07)); // 2.24 h
        assert_eq!(c, ErrorClass::Coarse, "{notes:?}");
        assert!(
            notes[0].starts_with("/random_particles/b: b = 2.24 h"),
            "{notes:?}"
        );
        assert_eq!(notes.len(), 1, "the random ones are one set: {notes:?}");
        assert_eq!(error_class(&random(32, 0.05)).0, ErrorClass::Unresolved);
        assert_eq!(error_class(&random(32, 0.1)).0, ErrorClass::Resolved);
    }
}
