//! The case format: parsing, error locations, validation, presets, canonical form and hash.

use shearflow_api::{
    Case, CaseError, ConformationArithmetic, Fidelity, FluidModel, Formulation, InitialFlow,
    Motion, Problem, ResolvedCase, ResolvedFluid, TimeStep, TransferKernel,
};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// A small valid case; tests append to it or replace lines in it.
const BASE: &str = r#"
name = "base"

[domain]
lx = 1.0
ly = 1.0
lz = 1.0

[flow]
re = 0.5

[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091

[numerics]
cells = 32

[run]
t_end = 2.0
"#;

fn base_with(from: &str, to: &str) -> String {
    assert!(BASE.contains(from), "BASE has no {from:?}");
    BASE.replacen(from, to, 1)
}

fn parse_error(text: &str) -> (String, String, Option<usize>) {
    match Case::from_toml_str(text) {
        Err(CaseError::Parse {
            pointer,
            message,
            line,
            ..
        }) => (pointer, message, line),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

fn problems(text: &str) -> Vec<Problem> {
    let case = Case::from_toml_str(text).expect("parses");
    case.validate().expect_err("must be refused")
}

fn pointers(problems: &[Problem]) -> BTreeSet<&str> {
    problems.iter().map(|p| p.pointer.as_str()).collect()
}

fn resolve(text: &str) -> ResolvedCase {
    let case = Case::from_toml_str(text).expect("parses");
    match case.validate() {
        Ok(resolved) => resolved,
        Err(problems) => panic!("refused: {problems:#?}"),
    }
}

/// The only problem of `text`, which must be at `pointer`.
fn single_problem(text: &str, pointer: &str) -> String {
    let problems = problems(text);
    assert_eq!(problems.len(), 1, "{problems:#?}");
    assert_eq!(problems[0].pointer, pointer, "{problems:#?}");
    problems[0].message.clone()
}

const FULL_TOML: &str = r#"
name = "full"

[domain]
lx = 1.0
ly = 1.0
lz = 0.5

[flow]
re = 0.5

[fluid]
model = "giesekus"
de = 1.0
alpha = 0.2
eta_r = 0.091

[initial]
flow = "rest"

[numerics]
fidelity = "draft"
dt = 0.001
lagrangian_spacing = 0.75

[run]
t_end = 20.0
sample_every = 0.05
checkpoint_every = 5.0

[[particles]]
a = 0.16667
b = 0.041667
position = [0.5, 0.0, 0.25]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"#;

/// A case of one randomly placed particle, in both formats.
const RANDOM_TOML: &str = r#"
[flow]
re = 0.5
[fluid]
model = "newtonian"
[numerics]
cells = 16
[run]
t_end = 1.0
[random_particles]
count = 1
a = 0.1
b = 0.07
seed = 7
"#;

const RANDOM_JSON: &str = r#"{"flow": {"re": 0.5}, "fluid": {"model": "newtonian"},
  "numerics": {"cells": 16}, "run": {"t_end": 1.0},
  "random_particles": {"count": 1, "a": 0.1, "b": 0.07, "seed": 7}}"#;

const FULL_JSON: &str = r#"{
  "name": "full",
  "domain": {"lx": 1.0, "ly": 1.0, "lz": 0.5},
  "flow": {"re": 0.5},
  "fluid": {"model": "giesekus", "de": 1.0, "alpha": 0.2, "eta_r": 0.091},
  "initial": {"flow": "rest"},
  "numerics": {"fidelity": "draft", "dt": 0.001, "lagrangian_spacing": 0.75},
  "run": {"t_end": 20.0, "sample_every": 0.05, "checkpoint_every": 5.0},
  "particles": [
    {"a": 0.16667, "b": 0.041667, "position": [0.5, 0.0, 0.25],
     "orientation": [0.0, 0.31, 0.95], "motion": "fixed-center"}
  ]
}"#;

// ---- round trips ----------------------------------------------------------------------------

#[test]
fn toml_and_json_of_the_same_case_are_equal_and_hash_equal() {
    let from_toml = Case::from_toml_str(FULL_TOML).unwrap();
    let from_json = Case::from_json_str(FULL_JSON).unwrap();
    assert_eq!(from_toml, from_json);
    assert_eq!(from_toml.canonical_json(), from_json.canonical_json());
    assert_eq!(from_toml.hash(), from_json.hash());

    let resolved_toml = from_toml.validate().unwrap();
    let resolved_json = from_json.validate().unwrap();
    assert_eq!(resolved_toml, resolved_json);
    assert_eq!(resolved_toml.hash(), resolved_json.hash());

    // What was parsed is what was written.
    assert_eq!(from_toml.particles.len(), 1);
    assert_eq!(from_toml.particles[0].motion, Motion::FixedCenter);
    assert_eq!(from_toml.initial.flow, InitialFlow::Rest);
    assert_eq!(from_toml.numerics.fidelity, Some(Fidelity::Draft));

    let (toml, json) = (
        Case::from_toml_str(RANDOM_TOML).unwrap(),
        Case::from_json_str(RANDOM_JSON).unwrap(),
    );
    assert_eq!(toml, json);
    assert_eq!(
        toml.validate().unwrap().hash(),
        json.validate().unwrap().hash()
    );
    assert_eq!(toml.random_particles.unwrap().seed, 7);
}

#[test]
fn a_case_written_as_toml_or_json_reads_back_equal() {
    let case = Case::from_toml_str(FULL_TOML).unwrap();
    let toml = case.to_toml_string().unwrap();
    assert_eq!(Case::from_toml_str(&toml).unwrap(), case, "{toml}");
    let json = case.canonical_json();
    assert_eq!(Case::from_json_str(&json).unwrap(), case, "{json}");
    assert_eq!(Case::from_json_str(&json).unwrap().canonical_json(), json);
}

#[test]
fn resolved_case_reads_back_from_its_canonical_json() {
    let resolved = resolve(FULL_TOML);
    let json = resolved.canonical_json();
    let back = ResolvedCase::from_json_str(&json).unwrap();
    assert_eq!(back, resolved);
    assert_eq!(back.canonical_json(), json);
    assert_eq!(back.hash(), resolved.hash());
    // The fluid is tagged by its model name.
    assert!(
        json.contains(r#""fluid":{"alpha":0.2,"de":1.0,"eta_r":0.091,"model":"giesekus"}"#),
        "{json}"
    );
    // Unknown fields are refused in the resolved form too.
    let tampered = json.replacen('{', r#"{"extra":1,"#, 1);
    assert!(ResolvedCase::from_json_str(&tampered).is_err());
}

#[test]
fn canonical_json_is_compact_with_sorted_keys() {
    let case = Case::from_toml_str(BASE).unwrap();
    let json = case.canonical_json();
    assert!(!json.contains(' ') && !json.contains('\n'), "{json}");
    assert!(
        json.starts_with(r#"{"domain":{"lx":1.0,"ly":1.0,"lz":1.0},"flow":{"re":0.5},"fluid":{"#),
        "{json}"
    );
    let keys = [
        "domain", "flow", "fluid", "initial", "name", "numerics", "run",
    ];
    let positions: Vec<usize> = keys
        .iter()
        .map(|k| json.find(&format!("\"{k}\":")).unwrap())
        .collect();
    assert!(positions.windows(2).all(|w| w[0] < w[1]), "{json}");
}

// ---- hash stability ------------------------------------------------------------------------

#[test]
fn hash_is_stable_across_key_and_table_order() {
    let reordered = r#"
[run]
t_end = 2.0

[numerics]
cells = 32

[fluid]
eta_r = 0.091
alpha = 0.2
de = 1.0
model = "giesekus"

[flow]
re = 0.5

[domain]
lz = 1.0
ly = 1.0
lx = 1.0
"#;
    // `name` must come before the first table in TOML; put it first in the reordered one too.
    let reordered = format!("name = \"base\"\n{reordered}");
    let a = Case::from_toml_str(BASE).unwrap();
    let b = Case::from_toml_str(&reordered).unwrap();
    assert_eq!(a.canonical_json(), b.canonical_json());
    assert_eq!(a.hash(), b.hash());
    assert_eq!(a.validate().unwrap().hash(), b.validate().unwrap().hash());

    // JSON with yet another key order.
    let json = r#"{"run":{"t_end":2},"numerics":{"cells":32},"name":"base",
        "fluid":{"eta_r":0.091,"model":"giesekus","alpha":0.2,"de":1},
        "flow":{"re":0.5},"domain":{"lz":1,"lx":1,"ly":1}}"#;
    let c = Case::from_json_str(json).unwrap();
    assert_eq!(a.hash(), c.hash());
}

#[test]
fn resolved_hash_ignores_how_defaults_and_presets_are_written() {
    let implicit = r#"
[flow]
re = 0.5
[fluid]
model = "newtonian"
[run]
t_end = 1.0
"#;
    let explicit = r#"
[domain]
lx = 1
ly = 1
lz = 1
[flow]
re = 0.5
[fluid]
model = "newtonian"
de = 0.0
[initial]
flow = "couette"
[numerics]
fidelity = "standard"
cells = 64
dt = "auto"
lagrangian_spacing = 1.0
[run]
t_end = 1.0
sample_every = 0.1
checkpoint_every = 10.0
"#;
    let a = Case::from_toml_str(implicit).unwrap();
    let b = Case::from_toml_str(explicit).unwrap();
    assert_ne!(a.hash(), b.hash(), "the submitted cases differ");
    assert_eq!(a.validate().unwrap().hash(), b.validate().unwrap().hash());
}

#[test]
fn hash_changes_when_a_number_changes() {
    let a = resolve(BASE);
    let b = resolve(&base_with("re = 0.5", "re = 0.50000001"));
    assert_ne!(a.hash(), b.hash());
    assert!(a.hash().starts_with("blake3:"));
    assert_eq!(a.hash().len(), "blake3:".len() + 64);
}

// ---- parse errors and their location -------------------------------------------------------

#[test]
fn unknown_top_level_field_is_refused_with_its_pointer() {
    let (pointer, message, line) = parse_error(&format!("nmae = \"typo\"\n{BASE}"));
    assert_eq!(pointer, "/nmae");
    assert!(message.contains("unknown field `nmae`"), "{message}");
    assert_eq!(line, Some(1));
}

#[test]
fn unknown_nested_field_is_refused_with_its_pointer_and_line() {
    let text = base_with("model = \"giesekus\"", "modle = \"giesekus\"");
    // The typo is unknown, and `model` is then missing: both are reported.
    let problems = Case::from_toml_str(&text).unwrap_err().problems();
    assert_eq!(problems.len(), 2, "{problems:#?}");
    assert_eq!(problems[1].pointer, "/fluid");
    assert!(problems[1].message.contains("missing field `model`"));
    let (pointer, message) = (&problems[0].pointer, &problems[0].message);
    assert_eq!(pointer, "/fluid/modle");
    assert!(message.contains("unknown field `modle`"), "{message}");
    assert!(
        message.contains("`model`"),
        "lists the expected fields: {message}"
    );
    let expected_line = text.lines().position(|l| l.starts_with("modle")).unwrap() + 1;
    assert!(
        message.ends_with(&format!("(line {expected_line}, column 1)")),
        "{message}"
    );
}

#[test]
fn unknown_field_in_a_particle_and_an_unknown_section_are_refused() {
    let text = format!(
        "{BASE}\n[[particles]]\na = 0.1\nb = 0.1\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\n\n[[particles]]\na = 0.1\nb = 0.1\nposition = [0.2, 0.0, 0.5]\norientation = [1, 0, 0]\ncolour = \"red\"\n"
    );
    assert_eq!(parse_error(&text).0, "/particles/1/colour");

    let text = format!("{BASE}\n[solver]\nthreads = 4\n");
    assert_eq!(parse_error(&text).0, "/solver");
}

#[test]
fn wrong_type_and_bad_enum_value_are_refused_with_their_pointers() {
    let (pointer, message, _) = parse_error(&base_with("re = 0.5", "re = \"low\""));
    assert_eq!(pointer, "/flow/re");
    assert!(message.contains("invalid type"), "{message}");

    let (pointer, message, _) = parse_error(&base_with("\"giesekus\"", "\"maxwell\""));
    assert_eq!(pointer, "/fluid/model");
    for model in ["newtonian", "oldroyd-b", "giesekus"] {
        assert!(message.contains(model), "{message}");
    }

    let (pointer, _, _) = parse_error(&base_with("cells = 32", "cells = -32"));
    assert_eq!(pointer, "/numerics/cells");
}

#[test]
fn missing_required_section_or_field_is_refused() {
    let (pointer, message, _) = parse_error(&base_with("[run]\nt_end = 2.0", ""));
    assert_eq!(pointer, "");
    assert!(message.contains("missing field `run`"), "{message}");

    let (pointer, message, _) = parse_error(&base_with("model = \"giesekus\"", ""));
    assert_eq!(pointer, "/fluid");
    assert!(message.contains("missing field `model`"), "{message}");
}

#[test]
fn toml_syntax_error_has_a_line_and_column() {
    let text = base_with("re = 0.5", "re = = 0.5");
    match Case::from_toml_str(&text) {
        Err(CaseError::Parse { line, column, .. }) => {
            let expected_line = text.lines().position(|l| l.starts_with("re =")).unwrap() + 1;
            assert_eq!(line, Some(expected_line));
            assert!(column.is_some());
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn json_errors_have_pointer_line_and_column() {
    let text = FULL_JSON.replacen("\"lagrangian_spacing\"", "\"lagrangian_spasing\"", 1);
    match Case::from_json_str(&text) {
        Err(CaseError::Parse {
            pointer,
            message,
            line,
            column,
        }) => {
            assert_eq!(pointer, "/numerics/lagrangian_spasing");
            assert!(message.contains("unknown field"), "{message}");
            assert!(!message.contains(" at line "), "{message}");
            let expected = text.lines().position(|l| l.contains("spasing")).unwrap() + 1;
            assert_eq!(line, Some(expected));
            assert!(column.is_some());
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
    let (pointer, _) = json_pointer_of(&FULL_JSON.replacen("[0.5, 0.0, 0.25]", "[0.5, 0.0]", 1));
    assert_eq!(pointer, "/particles/0/position");
    assert!(Case::from_json_str(&format!("{FULL_JSON} trailing")).is_err());
}

fn json_pointer_of(text: &str) -> (String, String) {
    match Case::from_json_str(text) {
        Err(CaseError::Parse {
            pointer, message, ..
        }) => (pointer, message),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn parse_error_converts_to_one_problem() {
    let err = Case::from_toml_str(&base_with("alpha = 0.2", "alfa = 0.2")).unwrap_err();
    let problems = err.problems();
    assert_eq!(problems.len(), 1);
    assert_eq!(problems[0].pointer, "/fluid/alfa");
    assert!(
        problems[0].message.contains("line"),
        "{}",
        problems[0].message
    );
    assert!(err.to_string().contains("/fluid/alfa"), "{err}");
}

// ---- dt -------------------------------------------------------------------------------------

#[test]
fn dt_is_auto_or_a_number() {
    let resolved = resolve(&base_with("cells = 32", "cells = 32\ndt = \"auto\""));
    assert_eq!(resolved.dt, TimeStep::Auto);

    let resolved = resolve(&base_with("cells = 32", "cells = 32\ndt = 0.001"));
    assert_eq!(resolved.dt, TimeStep::Fixed(0.001));

    // An integer is a number too.
    let resolved = resolve(&base_with("cells = 32", "cells = 32\ndt = 1"));
    assert_eq!(resolved.dt, TimeStep::Fixed(1.0));

    let (pointer, message, _) = parse_error(&base_with("cells = 32", "cells = 32\ndt = \"fast\""));
    assert_eq!(pointer, "/numerics/dt");
    assert!(message.contains("\"auto\""), "{message}");
    assert!(message.contains("fast"), "{message}");

    let message = single_problem(
        &base_with("cells = 32", "cells = 32\ndt = 0.0"),
        "/numerics/dt",
    );
    assert!(message.contains("> 0"), "{message}");
    single_problem(
        &base_with("cells = 32", "cells = 32\ndt = -1e-3"),
        "/numerics/dt",
    );
}

#[test]
fn dt_serializes_as_the_string_auto_or_a_number() {
    assert_eq!(serde_json::to_string(&TimeStep::Auto).unwrap(), "\"auto\"");
    assert_eq!(
        serde_json::to_string(&TimeStep::Fixed(5e-4)).unwrap(),
        "0.0005"
    );
    assert_eq!(
        serde_json::from_str::<TimeStep>("\"auto\"").unwrap(),
        TimeStep::Auto
    );
    assert!(serde_json::from_str::<TimeStep>("\"Auto\"").is_err());
    assert!(serde_json::from_str::<TimeStep>("null").is_err());
}

// ---- non-finite numbers ---------------------------------------------------------------------

#[test]
fn nan_and_inf_in_toml_are_refused_naming_the_field() {
    let message = single_problem(&base_with("re = 0.5", "re = nan"), "/flow/re");
    assert!(message.contains("re must be a finite number"), "{message}");
    assert!(message.contains("NaN"), "{message}");

    let message = single_problem(&base_with("lx = 1.0", "lx = inf"), "/domain/lx");
    assert!(message.contains("lx must be a finite number"), "{message}");

    single_problem(&base_with("eta_r = 0.091", "eta_r = -inf"), "/fluid/eta_r");
    single_problem(&base_with("t_end = 2.0", "t_end = +inf"), "/run/t_end");
    single_problem(
        &base_with("cells = 32", "cells = 32\ndt = nan"),
        "/numerics/dt",
    );

    let text = format!(
        "{BASE}\n[[particles]]\na = 0.1\nb = 0.05\nposition = [0.5, nan, 0.5]\norientation = [1, 0, inf]\n"
    );
    let problems = problems(&text);
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/particles/0/position/1", "/particles/0/orientation/2"]),
        "{problems:#?}"
    );
}

// ---- every problem at once ------------------------------------------------------------------

#[test]
fn five_problems_are_all_reported_with_their_pointers() {
    let text = r#"
[domain]
lx = -1.0

[flow]
re = 0.5

[fluid]
model = "giesekus"
de = 1.0
alpha = 0.7
eta_r = 0.091

[numerics]
cells = 2

[run]
t_end = 0.0

[[particles]]
a = 0.05
b = 0.1
position = [0.5, 0.0, 0.5]
orientation = [1.0, 0.0, 0.0]
"#;
    let problems = problems(text);
    assert_eq!(problems.len(), 5, "{problems:#?}");
    assert_eq!(
        pointers(&problems),
        BTreeSet::from([
            "/domain/lx",
            "/fluid/alpha",
            "/numerics/cells",
            "/run/t_end",
            "/particles/0/b",
        ])
    );
    // Each message states the allowed range and the value.
    let message = |pointer: &str| {
        problems
            .iter()
            .find(|p| p.pointer == pointer)
            .unwrap()
            .message
            .clone()
    };
    assert!(message("/domain/lx").contains("-1.0"));
    assert!(message("/fluid/alpha").contains("0 < alpha <= 0.5"));
    assert!(message("/fluid/alpha").contains("0.7"));
    assert!(message("/numerics/cells").contains("between 4 and 1024"));
    assert!(message("/run/t_end").contains("1e-6 <= t_end"));
    assert!(message("/particles/0/b").contains("b <= a"));

    // The same, through CaseError.
    let err = CaseError::from(problems.clone());
    assert_eq!(err.problems(), problems);
    let text = err.to_string();
    assert!(text.contains("5 problems"), "{text}");
    assert!(text.contains("/fluid/alpha: "), "{text}");
}

#[test]
fn problem_serializes_as_pointer_and_message() {
    let problem = Problem::new("/fluid/alpha", "too big");
    let json = serde_json::to_string(&problem).unwrap();
    assert_eq!(json, r#"{"pointer":"/fluid/alpha","message":"too big"}"#);
    assert_eq!(serde_json::from_str::<Problem>(&json).unwrap(), problem);
    assert_eq!(problem.to_string(), "/fluid/alpha: too big");
}

// ---- presets --------------------------------------------------------------------------------

#[test]
fn presets_resolve_and_explicit_fields_override_them() {
    let with_numerics = |numerics: &str| resolve(&base_with("cells = 32", numerics));

    let paper = with_numerics("fidelity = \"paper\"");
    assert_eq!((paper.cells, paper.ny), (128, 128));
    assert_eq!(paper.dt, TimeStep::Fixed(5e-4));
    assert_eq!((paper.nx, paper.nz), (128, 128));
    assert_eq!(paper.h, 1.0 / 128.0);

    let draft = with_numerics("fidelity = \"draft\"");
    assert_eq!((draft.cells, draft.dt), (32, TimeStep::Auto));

    let standard = with_numerics("fidelity = \"standard\"");
    assert_eq!((standard.cells, standard.dt), (64, TimeStep::Auto));

    let default = with_numerics("");
    assert_eq!((default.cells, default.dt), (64, TimeStep::Auto));
    assert_eq!(default.lagrangian_spacing, 1.0);

    let overridden = with_numerics("fidelity = \"paper\"\ncells = 48");
    assert_eq!(overridden.cells, 48);
    assert_eq!(overridden.dt, TimeStep::Fixed(5e-4));

    let overridden = with_numerics("fidelity = \"paper\"\ndt = \"auto\"");
    assert_eq!((overridden.cells, overridden.dt), (128, TimeStep::Auto));
}

#[test]
fn grid_follows_the_domain() {
    let resolved = resolve(&base_with(
        "lx = 1.0\nly = 1.0\nlz = 1.0",
        "lx = 2.0\nly = 0.5\nlz = 0.25",
    ));
    assert_eq!(resolved.h, 0.5 / 32.0);
    assert_eq!((resolved.nx, resolved.ny, resolved.nz), (128, 32, 16));
    assert_eq!(resolved.total_cells(), 128 * 32 * 16);
}

#[test]
fn lengths_that_are_not_whole_cells_are_refused_with_suggestions() {
    let message = single_problem(&base_with("lx = 1.0", "lx = 0.3"), "/domain/lx");
    assert!(message.contains("9.6"), "{message}");
    assert!(message.contains("lx = 0.28125 (9 cells)"), "{message}");
    assert!(message.contains("lx = 0.3125 (10 cells)"), "{message}");

    let message = single_problem(&base_with("lz = 1.0", "lz = 0.03125"), "/domain/lz");
    assert!(message.contains("at least 2"), "{message}");

    // A bad lz does not hide a bad lx.
    let text = base_with(
        "lx = 1.0\nly = 1.0\nlz = 1.0",
        "lx = 0.3\nly = 1.0\nlz = inf",
    );
    let problems = problems(&text);
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/domain/lx", "/domain/lz"])
    );

    // Within the tolerance: 0.1 / (1/30) is 3.0000000000000004.
    let resolved =
        resolve(&base_with("cells = 32", "cells = 30").replacen("lx = 1.0", "lx = 0.1", 1));
    assert_eq!(resolved.nx, 3);
}

#[test]
fn cells_and_lagrangian_spacing_ranges() {
    single_problem(&base_with("cells = 32", "cells = 3"), "/numerics/cells");
    single_problem(&base_with("cells = 32", "cells = 2048"), "/numerics/cells");
    resolve(&base_with("cells = 32", "cells = 4"));
    let spacing = |s: &str| {
        base_with(
            "cells = 32",
            &format!("cells = 32\nlagrangian_spacing = {s}"),
        )
    };
    single_problem(&spacing("0.25"), "/numerics/lagrangian_spacing");
    single_problem(&spacing("2.5"), "/numerics/lagrangian_spacing");
    assert_eq!(resolve(&spacing("2.0")).lagrangian_spacing, 2.0);
    assert_eq!(resolve(&spacing("0.3")).lagrangian_spacing, 0.3);
}

/// `numerics.transfer_kernel`: trilinear by default; the default is left out of the canonical
/// form (the hash of a case that does not name a kernel is unchanged, and writing the default
/// out changes nothing), another kernel is another hash; an unknown name is refused at
/// `/numerics/transfer_kernel` with the allowed names.
#[test]
fn transfer_kernel_defaults_to_trilinear_and_enters_the_hash_only_when_another() {
    let kernel = |k: &str| {
        base_with(
            "cells = 32",
            &format!("cells = 32\ntransfer_kernel = \"{k}\""),
        )
    };
    let default = resolve(BASE);
    assert_eq!(default.transfer_kernel, TransferKernel::Trilinear);
    assert!(!default.canonical_json().contains("transfer_kernel"));
    let explicit = resolve(&kernel("trilinear"));
    assert_eq!(explicit.hash(), default.hash());
    let mut hashes = BTreeSet::new();
    for (name, k) in [
        ("trilinear", TransferKernel::Trilinear),
        ("roma3", TransferKernel::Roma3),
        ("peskin4", TransferKernel::Peskin4),
    ] {
        let r = resolve(&kernel(name));
        assert_eq!(r.transfer_kernel, k);
        assert_eq!(k.as_str(), name);
        assert_eq!(
            r.canonical_json()
                .contains(&format!("\"transfer_kernel\":\"{name}\"")),
            name != "trilinear"
        );
        let back = ResolvedCase::from_json_str(&r.canonical_json()).unwrap();
        assert_eq!(back.transfer_kernel, k);
        hashes.insert(r.hash());
    }
    assert_eq!(hashes.len(), 3);
    let (pointer, message, line) = parse_error(&kernel("quintic"));
    assert_eq!(pointer, "/numerics/transfer_kernel");
    assert!(line.is_some());
    for name in ["trilinear", "roma3", "peskin4"] {
        assert!(message.contains(name), "{message}");
    }
}

/// `numerics.conformation_arithmetic`: f64 by default and left out of the canonical form (the
/// hash of a case that does not name it is unchanged); f32 is another hash and round-trips; a
/// Newtonian fluid, which has no conformation tensor, refuses f32 at the field's pointer (and
/// accepts the default written out); an unknown name is refused with the allowed ones.
#[test]
fn conformation_arithmetic_defaults_to_f64_and_is_refused_without_a_polymer() {
    let arithmetic = |a: &str| {
        base_with(
            "cells = 32",
            &format!("cells = 32\nconformation_arithmetic = \"{a}\""),
        )
    };
    let default = resolve(BASE);
    assert_eq!(default.conformation_arithmetic, ConformationArithmetic::F64);
    assert!(!default.canonical_json().contains("conformation_arithmetic"));
    assert_eq!(resolve(&arithmetic("f64")).hash(), default.hash());
    let f32 = resolve(&arithmetic("f32"));
    assert_eq!(f32.conformation_arithmetic, ConformationArithmetic::F32);
    assert!(
        f32.canonical_json()
            .contains("\"conformation_arithmetic\":\"f32\"")
    );
    assert_ne!(f32.hash(), default.hash());
    let back = ResolvedCase::from_json_str(&f32.canonical_json()).unwrap();
    assert_eq!(back.conformation_arithmetic, ConformationArithmetic::F32);
    let newtonian = |a: &str| {
        arithmetic(a).replace(
            "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091",
            "model = \"newtonian\"",
        )
    };
    let message = single_problem(&newtonian("f32"), "/numerics/conformation_arithmetic");
    assert!(message.contains("newtonian"), "{message}");
    assert_eq!(
        resolve(&newtonian("f64")).conformation_arithmetic,
        ConformationArithmetic::F64
    );
    let (pointer, message, _) = parse_error(&arithmetic("f16"));
    assert_eq!(pointer, "/numerics/conformation_arithmetic");
    for name in ["f64", "f32"] {
        assert!(message.contains(name), "{message}");
    }
}

/// `fluid.formulation`: `conformation` by default and left out of the canonical form (the hash
/// of a case that does not name it is unchanged); `log` is another hash and round-trips; a
/// Newtonian fluid refuses `log` at the field's pointer, `de = 0` ignores it with a note, and
/// `log` with the f32 arithmetic is refused at that field's pointer; an unknown name is
/// refused with the allowed ones.
#[test]
fn formulation_defaults_to_conformation_and_log_is_refused_where_it_does_not_apply() {
    let with = |f: &str| {
        base_with(
            "eta_r = 0.091",
            &format!("eta_r = 0.091\nformulation = \"{f}\""),
        )
    };
    let default = resolve(BASE);
    assert_eq!(default.formulation, Formulation::Conformation);
    assert!(!default.canonical_json().contains("formulation"));
    assert_eq!(resolve(&with("conformation")).hash(), default.hash());
    let log = resolve(&with("log"));
    assert_eq!(log.formulation, Formulation::Log);
    assert!(log.canonical_json().contains("\"formulation\":\"log\""));
    assert_ne!(log.hash(), default.hash());
    let back = ResolvedCase::from_json_str(&log.canonical_json()).unwrap();
    assert_eq!(back.formulation, Formulation::Log);
    let newtonian = base_with(
        "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091",
        "model = \"newtonian\"\nformulation = \"log\"",
    );
    let message = single_problem(&newtonian, "/fluid/formulation");
    assert!(message.contains("newtonian"), "{message}");
    let de0 = resolve(&with("log").replace("de = 1.0", "de = 0.0"));
    assert_eq!(de0.formulation, Formulation::Conformation);
    assert!(
        de0.notes
            .iter()
            .any(|n| n.contains("formulation = \"log\" is ignored"))
    );
    let f32 = with("log").replace(
        "cells = 32",
        "cells = 32\nconformation_arithmetic = \"f32\"",
    );
    let message = single_problem(&f32, "/numerics/conformation_arithmetic");
    assert!(message.contains("f64 only"), "{message}");
    let (pointer, message, _) = parse_error(&with("exp"));
    assert_eq!(pointer, "/fluid/formulation");
    for name in ["conformation", "log"] {
        assert!(message.contains(name), "{message}");
    }
}

// ---- fluid ----------------------------------------------------------------------------------

const FLUID: &str = "model = \"giesekus\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091";

fn with_fluid(fluid: &str) -> String {
    base_with(FLUID, fluid)
}

#[test]
fn fluid_resolves_per_model() {
    assert_eq!(
        resolve(BASE).fluid,
        ResolvedFluid::Giesekus {
            de: 1.0,
            alpha: 0.2,
            eta_r: 0.091
        }
    );
    let oldroyd = resolve(&with_fluid(
        "model = \"oldroyd-b\"\nde = 2.0\neta_r = 0.5\nalpha = 0",
    ));
    assert_eq!(
        oldroyd.fluid,
        ResolvedFluid::OldroydB {
            de: 2.0,
            eta_r: 0.5
        }
    );
    assert_eq!(oldroyd.fluid.alpha(), 0.0);
    let newtonian = resolve(&with_fluid("model = \"newtonian\""));
    assert_eq!(newtonian.fluid, ResolvedFluid::Newtonian);
    assert!(newtonian.notes.is_empty());
    assert_eq!(newtonian.fluid.eta_r(), 1.0);
}

#[test]
fn newtonian_ignores_eta_r_with_a_note_and_refuses_de_and_alpha() {
    let resolved = resolve(&with_fluid("model = \"newtonian\"\neta_r = 0.091\nde = 0"));
    assert_eq!(resolved.fluid, ResolvedFluid::Newtonian);
    assert_eq!(resolved.notes.len(), 1);
    assert!(resolved.notes[0].contains("eta_r"), "{:?}", resolved.notes);

    let problems = problems(&with_fluid("model = \"newtonian\"\nde = 1.0\nalpha = 0.1"));
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/fluid/de", "/fluid/alpha"])
    );
    assert!(problems[0].message.contains("absent or 0"));
}

#[test]
fn zero_deborah_number_is_newtonian() {
    for fluid in [
        "model = \"oldroyd-b\"\nde = 0.0\neta_r = 0.091",
        "model = \"oldroyd-b\"\nde = 0",
        "model = \"giesekus\"\nde = 0.0\nalpha = 0.2\neta_r = 0.091",
        "model = \"giesekus\"\nde = 0.0",
    ] {
        let resolved = resolve(&with_fluid(fluid));
        assert_eq!(resolved.fluid, ResolvedFluid::Newtonian, "{fluid}");
        assert!(
            resolved.notes.iter().any(|n| n.contains("de = 0")),
            "{:?}",
            resolved.notes
        );
    }
}

#[test]
fn viscoelastic_models_require_their_parameters() {
    let message = single_problem(
        &with_fluid("model = \"oldroyd-b\"\neta_r = 0.091"),
        "/fluid/de",
    );
    assert!(message.contains("required"), "{message}");

    let problems = problems(&with_fluid("model = \"giesekus\""));
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/fluid/de", "/fluid/alpha", "/fluid/eta_r"])
    );

    let message = single_problem(
        &with_fluid("model = \"giesekus\"\nde = 1.0\nalpha = 0.0\neta_r = 0.091"),
        "/fluid/alpha",
    );
    assert!(
        message.contains("use model = \"oldroyd-b\" for alpha = 0"),
        "{message}"
    );

    single_problem(
        &with_fluid("model = \"giesekus\"\nde = 1.0\nalpha = 0.51\neta_r = 0.091"),
        "/fluid/alpha",
    );
    resolve(&with_fluid(
        "model = \"giesekus\"\nde = 1.0\nalpha = 0.5\neta_r = 1.0",
    ));
    single_problem(
        &with_fluid("model = \"oldroyd-b\"\nde = 1.0\nalpha = 0.2\neta_r = 0.091"),
        "/fluid/alpha",
    );
    single_problem(
        &with_fluid("model = \"oldroyd-b\"\nde = 1.0\neta_r = 0.0"),
        "/fluid/eta_r",
    );
    single_problem(
        &with_fluid("model = \"oldroyd-b\"\nde = 1.0\neta_r = 1.5"),
        "/fluid/eta_r",
    );
    single_problem(
        &with_fluid("model = \"oldroyd-b\"\nde = 1001.0\neta_r = 0.5"),
        "/fluid/de",
    );
    single_problem(
        &with_fluid("model = \"oldroyd-b\"\nde = -1.0\neta_r = 0.5"),
        "/fluid/de",
    );
    assert_eq!(FluidModel::OldroydB.to_string(), "oldroyd-b");
}

#[test]
fn reynolds_number_range() {
    single_problem(&base_with("re = 0.5", "re = 0.0"), "/flow/re");
    single_problem(&base_with("re = 0.5", "re = 1e5"), "/flow/re");
    assert_eq!(resolve(&base_with("re = 0.5", "re = 1e4")).re, 1e4);
}

// ---- run ------------------------------------------------------------------------------------

#[test]
fn run_defaults_and_ranges() {
    let resolved = resolve(BASE);
    assert_eq!(resolved.sample_every, 0.1);
    assert_eq!(resolved.checkpoint_every, 10.0);
    assert_eq!(resolved.t_end, 2.0);

    let short = resolve(&base_with("t_end = 2.0", "t_end = 0.05"));
    assert_eq!(short.sample_every, 0.05);

    let message = single_problem(
        &base_with("t_end = 2.0", "t_end = 2.0\nsample_every = 3.0"),
        "/run/sample_every",
    );
    assert!(message.contains("<= t_end"), "{message}");
    single_problem(&base_with("t_end = 2.0", "t_end = 2e7"), "/run/t_end");
    single_problem(
        &base_with("t_end = 2.0", "t_end = 2.0\ncheckpoint_every = 0"),
        "/run/checkpoint_every",
    );
}

// ---- particles ------------------------------------------------------------------------------

fn with_particle(a: f64, b: f64, position: [f64; 3], orientation: [f64; 3]) -> String {
    format!(
        "{BASE}\n[[particles]]\na = {a:?}\nb = {b:?}\nposition = {position:?}\norientation = {orientation:?}\n"
    )
}

#[test]
fn particle_through_a_wall_is_refused_at_its_position() {
    // Upright (along y) near the top wall: half-height a = 0.1, gap 0.5 - 0.45 - 0.1 < 0.
    let message = single_problem(
        &with_particle(0.1, 0.05, [0.5, 0.45, 0.5], [0.0, 1.0, 0.0]),
        "/particles/0/position",
    );
    assert!(message.contains("particle 0"), "{message}");
    assert!(message.contains("top wall"), "{message}");
    assert!(message.contains("gap = "), "{message}");

    // The same particle lying flat (along x) fits: half-height b = 0.05.
    resolve(&with_particle(0.1, 0.05, [0.5, 0.42, 0.5], [1.0, 0.0, 0.0]));

    // Bottom wall, tilted: the closed-form half-height sqrt(b^2 + (a^2 - b^2) p_y^2).
    let (a, b) = (0.16667_f64, 0.041667_f64);
    let p = [0.0_f64, 0.31, 0.95];
    let py = p[1] / (p[1] * p[1] + p[2] * p[2]).sqrt();
    let half_height = (b * b + (a * a - b * b) * py * py).sqrt();
    let inside = -0.5 + half_height + 1e-6;
    resolve(&with_particle(a, b, [0.5, inside, 0.5], p));
    let outside = -0.5 + half_height - 1e-6;
    let message = single_problem(
        &with_particle(a, b, [0.5, outside, 0.5], p),
        "/particles/0/position",
    );
    assert!(message.contains("bottom wall"), "{message}");

    // Taller than the gap.
    let message = single_problem(
        &with_particle(0.6, 0.05, [0.5, 0.0, 0.5], [0.0, 1.0, 0.0]),
        "/particles/0/position",
    );
    assert!(message.contains("does not fit"), "{message}");
}

#[test]
fn particle_orientation_is_normalised_and_must_not_be_zero() {
    let resolved = resolve(&with_particle(0.1, 0.05, [0.5, 0.0, 0.5], [0.0, 3.0, 4.0]));
    let p = resolved.particles[0].orientation;
    assert!((p[0]).abs() < 1e-15 && (p[1] - 0.6).abs() < 1e-15 && (p[2] - 0.8).abs() < 1e-15);
    assert_eq!(resolved.particles[0].motion, Motion::Free);

    single_problem(
        &with_particle(0.1, 0.05, [0.5, 0.0, 0.5], [0.0, 0.0, 0.0]),
        "/particles/0/orientation",
    );
}

#[test]
fn particle_must_be_inside_the_box_and_well_shaped() {
    single_problem(
        &with_particle(0.1, 0.05, [1.0, 0.0, 0.5], [1.0, 0.0, 0.0]),
        "/particles/0/position/0",
    );
    single_problem(
        &with_particle(0.1, 0.05, [0.5, 0.0, -0.1], [1.0, 0.0, 0.0]),
        "/particles/0/position/2",
    );
    single_problem(
        &with_particle(0.1, 0.05, [0.5, 0.5, 0.5], [1.0, 0.0, 0.0]),
        "/particles/0/position/1",
    );
    single_problem(
        &with_particle(0.1, 0.0, [0.5, 0.0, 0.5], [1.0, 0.0, 0.0]),
        "/particles/0/b",
    );
    single_problem(
        &with_particle(-0.1, 0.05, [0.5, 0.0, 0.5], [1.0, 0.0, 0.0]),
        "/particles/0/a",
    );
    // A sphere (a = b) is fine.
    resolve(&with_particle(0.1, 0.1, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]));
}

#[test]
fn particle_longer_than_the_period_overlaps_its_own_image() {
    let text = with_particle(0.3, 0.05, [0.25, 0.0, 0.1], [1.0, 0.0, 0.0])
        .replacen("lx = 1.0", "lx = 0.5", 1);
    let message = single_problem(&text, "/particles/0");
    assert!(message.contains("own periodic image along x"), "{message}");
    // Turned across the flow it fits in x, but not in z if lz is short.
    let text = with_particle(0.3, 0.05, [0.25, 0.0, 0.1], [0.0, 0.0, 1.0])
        .replacen("lx = 1.0", "lx = 0.5", 1)
        .replacen("lz = 1.0", "lz = 0.5", 1);
    let message = single_problem(&text, "/particles/0");
    assert!(message.contains("along z"), "{message}");
}

#[test]
fn random_particles_ranges_and_volume_fraction() {
    let random = |count: u32, a: f64, b: f64| {
        format!("{BASE}\n[random_particles]\ncount = {count}\na = {a:?}\nb = {b:?}\nseed = 1\n")
    };
    resolve(&random(1, 0.16667, 0.041667));
    single_problem(&random(0, 0.1, 0.05), "/random_particles/count");
    single_problem(&random(10_001, 0.01, 0.01), "/random_particles/count");
    single_problem(&random(1, 0.05, 0.1), "/random_particles/b");
    // More particles than the planner runs are refused here too.
    let message = single_problem(&random(65, 0.02, 0.01), "/random_particles/count");
    assert!(message.contains("at most 64 particles"), "{message}");
    resolve(&random(54, 0.16667, 0.041667));
    let explicit =
        "\n[[particles]]\na = 0.1\nb = 0.05\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\n";
    let message = single_problem(
        &format!("{}{explicit}", random(64, 0.02, 0.01)),
        "/random_particles/count",
    );
    assert!(message.contains("65 particles"), "{message}");
    resolve(&format!("{}{explicit}", random(63, 0.02, 0.01)));
    let many: String = std::iter::repeat_n(explicit, 65).collect();
    let message = single_problem(&format!("{BASE}{many}"), "/particles");
    assert!(message.contains("65 particles"), "{message}");

    // 100 spheres of radius 0.1 fill 100 * 4.19e-3 = 0.42 of the unit box.
    let full = problems(&random(100, 0.1, 0.1));
    assert_eq!(pointers(&full), BTreeSet::from(["/random_particles/count"]));
    let message = &full
        .iter()
        .find(|p| p.message.contains("volume fraction"))
        .expect("a volume-fraction problem")
        .message;
    assert!(message.contains("0.4189"), "{message}");

    // Explicit particles count towards the volume fraction too.
    let mut text = BASE.to_owned();
    for i in 0..8 {
        let x = 0.05 + 0.12 * f64::from(i);
        text.push_str(&format!(
            "\n[[particles]]\na = 0.24\nb = 0.24\nposition = [{x:?}, 0.0, 0.5]\norientation = [1, 0, 0]\n"
        ));
    }
    let problems = problems(&text);
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/particles"]),
        "{problems:#?}"
    );

    let seed = format!("{BASE}\n[random_particles]\ncount = 1\na = 0.1\nb = 0.1\nseed = 1\n");
    let json = Case::from_toml_str(&seed)
        .unwrap()
        .canonical_json()
        .replace("\"seed\":1", "\"seed\":18446744073709551615");
    let problems = Case::from_json_str(&json).unwrap().validate().unwrap_err();
    assert_eq!(
        pointers(&problems),
        BTreeSet::from(["/random_particles/seed"])
    );
}

// ---- files ----------------------------------------------------------------------------------

fn examples_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

#[test]
fn every_example_parses_and_validates() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(examples_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let case = Case::from_path(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let resolved = case
            .validate()
            .unwrap_or_else(|p| panic!("{}: {}", path.display(), CaseError::Invalid(p)));
        assert!(
            resolved.notes.is_empty(),
            "{}: {:?}",
            path.display(),
            resolved.notes
        );
        // Each example names itself after its file.
        let stem = path.file_stem().unwrap().to_str().unwrap().to_owned();
        assert_eq!(case.name.as_deref(), Some(stem.as_str()));
        names.push(stem);
    }
    names.sort();
    for expected in [
        "giesekus-3d-de1",
        "giesekus-couette-de1",
        "newtonian-startup",
        "oldroyd-b-startup",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "missing {expected}: {names:?}"
        );
    }
}

#[test]
fn examples_say_what_their_descriptions_say() {
    let load = |name: &str| {
        Case::from_path(&examples_dir().join(format!("{name}.toml")))
            .unwrap()
            .validate()
            .unwrap()
    };
    let newtonian = load("newtonian-startup");
    assert_eq!(newtonian.fluid, ResolvedFluid::Newtonian);
    assert_eq!(newtonian.initial_flow, InitialFlow::Rest);
    assert_eq!((newtonian.nx, newtonian.ny, newtonian.nz), (4, 32, 4));
    assert_eq!(
        (newtonian.re, newtonian.t_end, newtonian.sample_every),
        (0.5, 0.5, 0.01)
    );

    let giesekus = load("giesekus-couette-de1");
    let paper_fluid = ResolvedFluid::Giesekus {
        de: 1.0,
        alpha: 0.2,
        eta_r: 0.091,
    };
    assert_eq!(giesekus.fluid, paper_fluid);
    assert_eq!(giesekus.initial_flow, InitialFlow::Rest);
    assert_eq!((giesekus.nx, giesekus.ny, giesekus.nz), (4, 32, 4));
    assert_eq!((giesekus.t_end, giesekus.sample_every), (20.0, 0.1));

    let oldroyd = load("oldroyd-b-startup");
    assert_eq!(
        oldroyd.fluid,
        ResolvedFluid::OldroydB {
            de: 1.0,
            eta_r: 0.091
        }
    );
    assert_eq!(oldroyd.initial_flow, InitialFlow::Rest);
    assert_eq!(
        (oldroyd.nx, oldroyd.ny, oldroyd.nz, oldroyd.t_end),
        (4, 32, 4, 5.0)
    );

    let full = load("giesekus-3d-de1");
    assert_eq!(full.fluid, paper_fluid);
    assert_eq!(full.initial_flow, InitialFlow::Couette);
    assert_eq!((full.nx, full.ny, full.nz, full.t_end), (32, 32, 32, 2.0));
}

#[test]
fn from_path_picks_the_format_by_extension() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("shearflow-api-from-path");
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("case.json");
    std::fs::write(&json, FULL_JSON).unwrap();
    assert_eq!(
        Case::from_path(&json).unwrap(),
        Case::from_toml_str(FULL_TOML).unwrap()
    );

    let yaml = dir.join("case.yaml");
    std::fs::write(&yaml, FULL_JSON).unwrap();
    assert!(matches!(
        Case::from_path(&yaml),
        Err(CaseError::UnknownFormat { .. })
    ));

    let missing = dir.join("missing.toml");
    let err = Case::from_path(&missing).unwrap_err();
    assert!(matches!(err, CaseError::Io { .. }), "{err:?}");
    assert!(err.to_string().contains("missing.toml"), "{err}");
    assert!(err.problems().is_empty());
}

// ---- cost limits ----------------------------------------------------------------------------

/// Issue 19: a typo must not buy a month of CPU. Steps (a fixed `dt`), samples and checkpoints
/// above the stated limits are refused, each at its own field, all together.
#[test]
fn cost_limits_refuse_too_many_steps_samples_and_checkpoints_each_at_its_field() {
    let message = single_problem(
        &base_with("cells = 32", "cells = 32\ndt = 1e-300"),
        "/numerics/dt",
    );
    assert!(message.contains("at most 10000000 steps"), "{message}");
    let message = single_problem(
        &base_with("t_end = 2.0", "t_end = 2.0\nsample_every = 1e-5"),
        "/run/sample_every",
    );
    assert!(
        message.contains("200000 samples") && message.contains("at most 100000"),
        "{message}"
    );
    let message = single_problem(
        &base_with("t_end = 2.0", "t_end = 2.0\ncheckpoint_every = 1e-12"),
        "/run/checkpoint_every",
    );
    assert!(message.contains("at most 10000"), "{message}");

    let all = problems(
        &base_with(
            "t_end = 2.0",
            "t_end = 2.0\nsample_every = 1e-5\ncheckpoint_every = 1e-12",
        )
        .replace("cells = 32", "cells = 32\ndt = 1e-300"),
    );
    assert_eq!(
        pointers(&all),
        BTreeSet::from(["/numerics/dt", "/run/sample_every", "/run/checkpoint_every"]),
        "{all:#?}"
    );

    // At the limits: accepted.
    let at = resolve(
        &base_with(
            "t_end = 2.0",
            "t_end = 2.0\nsample_every = 2e-5\ncheckpoint_every = 2e-4",
        )
        .replace("cells = 32", "cells = 32\ndt = 2e-7"),
    );
    assert_eq!(at.sample_every, 2e-5);
    assert_eq!(
        shearflow_api::intervals(at.t_end, at.sample_every),
        shearflow_api::MAX_SAMPLES as f64
    );
}

// ---- several structural errors --------------------------------------------------------------

/// Issue 16 §5: an unknown field, a missing section and a value of the wrong type are reported
/// together, in TOML and in JSON, the parser's first with its line.
#[test]
fn several_structural_errors_are_reported_together() {
    let toml = base_with("lz = 1.0", "lz = 1.0\ncolour = \"red\"")
        .replace("re = 0.5", "re = \"low\"")
        .replace("[run]\nt_end = 2.0\n", "");
    let json = r#"{"domain": {"lx": 1.0, "colour": "red"}, "flow": {"re": "low"},
        "fluid": {"model": "newtonian"}}"#;
    for (format, result) in [
        ("toml", Case::from_toml_str(&toml)),
        ("json", Case::from_json_str(json)),
    ] {
        let error = result.expect_err(format);
        assert!(
            matches!(error, CaseError::Structure(_)),
            "{format}: {error:?}"
        );
        let problems = error.problems();
        assert_eq!(
            pointers(&problems),
            BTreeSet::from(["", "/domain/colour", "/flow/re"]),
            "{format}: {problems:#?}"
        );
        let text = error.to_string();
        assert!(text.contains("3 problems"), "{text}");
        assert!(text.contains("missing field `run`"), "{format}: {text}");
        assert!(text.contains("unknown field `colour`"), "{format}: {text}");
        assert!(
            text.contains("invalid type: string \"low\""),
            "{format}: {text}"
        );
        assert!(
            text.contains("(line "),
            "{format}: the parser's error keeps its line: {text}"
        );
    }
}

#[test]
fn output_intervals_resolve_and_leave_the_hash_of_a_case_without_them_unchanged() {
    let plain = resolve(BASE);
    assert!(plain.output.is_empty());
    assert!(!plain.canonical_json().contains("output"));
    let with = resolve(&format!(
        "{BASE}\n[output]\nfields_every = 0.5\nprofiles_every = 0.25\n"
    ));
    assert_eq!(with.output.fields_every, Some(0.5));
    assert_eq!(with.output.profiles_every, Some(0.25));
    assert_ne!(
        with.hash(),
        plain.hash(),
        "outputs asked for are part of the run"
    );
    let empty = resolve(&format!("{BASE}\n[output]\n"));
    assert_eq!(
        empty.hash(),
        plain.hash(),
        "an empty [output] asks for nothing"
    );
}

#[test]
fn bad_output_intervals_are_refused_together_with_their_pointers_and_limits() {
    let p = problems(&format!(
        "{BASE}\n[output]\nfields_every = 0.001\nprofiles_every = -1.0\n"
    ));
    assert_eq!(
        pointers(&p),
        BTreeSet::from(["/output/fields_every", "/output/profiles_every"])
    );
    let fields = p
        .iter()
        .find(|p| p.pointer == "/output/fields_every")
        .unwrap();
    assert!(
        fields.message.contains("2000 field snapshots") && fields.message.contains("at most 1000"),
        "{}",
        fields.message
    );
    let late = single_problem(
        &format!("{BASE}\n[output]\nfields_every = 3.0\n"),
        "/output/fields_every",
    );
    assert!(late.contains("<= t_end = 2"), "{late}");
    // reported beside the problems of other sections, not after them
    let both = problems(&format!(
        "{}\n[output]\nprofiles_every = 0.0\n",
        base_with("re = 0.5", "re = -1.0")
    ));
    assert_eq!(
        pointers(&both),
        BTreeSet::from(["/flow/re", "/output/profiles_every"])
    );
    let unknown = parse_error(&format!("{BASE}\n[output]\nfield_every = 1.0\n"));
    assert_eq!(unknown.0, "/output/field_every");
}

/// BASE with one particle and `lines` in `[output]`.
fn with_windows(lines: &str) -> String {
    format!(
        "{}\n[output]\n{lines}\n",
        with_particle(0.1, 0.05, [0.5, 0.0, 0.5], [1.0, 0.0, 0.0])
    )
}

#[test]
fn particle_windows_resolve_with_one_phi_bin_per_cell_by_default() {
    let plain = resolve(&with_particle(0.1, 0.05, [0.5, 0.0, 0.5], [1.0, 0.0, 0.0]));
    let with = resolve(&with_windows("particle_windows = [[0.5, 1.0], [1.0, 2.0]]"));
    assert_eq!(with.output.particle_windows, vec![[0.5, 1.0], [1.0, 2.0]]);
    assert_eq!(
        with.output.phi_bins,
        Some(32),
        "one bin per cell across the gap"
    );
    assert_ne!(with.hash(), plain.hash());
    let explicit = resolve(&with_windows(
        "particle_windows = [[0.5, 1.0], [1.0, 2.0]]\nphi_bins = 32",
    ));
    assert_eq!(explicit.hash(), with.hash(), "the default written out");
    let other = resolve(&with_windows(
        "particle_windows = [[0.5, 1.0]]\nphi_bins = 8",
    ));
    assert_eq!(other.output.phi_bins, Some(8));
    // an empty list asks for nothing
    let empty = resolve(&with_windows("particle_windows = []"));
    assert_eq!(empty.hash(), plain.hash());
    assert!(empty.output.is_empty());
}

#[test]
fn bad_particle_windows_are_refused_naming_each_window() {
    // outside the run, reversed, overlapping the one before, a NaN bound: all reported
    let p = problems(&with_windows(
        "particle_windows = [[-0.5, 0.5], [0.4, 0.8], [1.2, 1.0], [1.5, 2.5], [nan, 2.0]]",
    ));
    let message = |pointer: &str| {
        p.iter()
            .find(|p| p.pointer == pointer)
            .unwrap_or_else(|| panic!("no problem at {pointer}: {p:#?}"))
            .message
            .clone()
    };
    assert_eq!(
        pointers(&p),
        BTreeSet::from([
            "/output/particle_windows/0",
            "/output/particle_windows/1",
            "/output/particle_windows/2",
            "/output/particle_windows/3",
            "/output/particle_windows/4/0",
        ]),
        "{p:#?}"
    );
    assert!(message("/output/particle_windows/0").contains("inside the run, [0, t_end = 2.0]"));
    assert!(message("/output/particle_windows/1").contains("must not overlap"));
    assert!(message("/output/particle_windows/2").contains("t_start < t_end"));
    assert!(message("/output/particle_windows/3").contains("inside the run"));
    assert!(message("/output/particle_windows/4/0").contains("finite"));
    // touching windows are fine; too many are not
    resolve(&with_windows("particle_windows = [[0.0, 1.0], [1.0, 2.0]]"));
    let many: Vec<String> = (0..101)
        .map(|k| format!("[{:?}, {:?}]", k as f64 * 0.01, (k + 1) as f64 * 0.01))
        .collect();
    let too_many = single_problem(
        &with_windows(&format!("particle_windows = [{}]", many.join(", "))),
        "/output/particle_windows",
    );
    assert!(
        too_many.contains("101 particle_windows: at most 100"),
        "{too_many}"
    );
    // statistics of particles need particles
    let none = single_problem(
        &format!("{BASE}\n[output]\nparticle_windows = [[0.0, 1.0]]\n"),
        "/output/particle_windows",
    );
    assert!(none.contains("this case has none"), "{none}");
    // phi_bins: in range, and with windows only
    let bins = single_problem(
        &with_windows("particle_windows = [[0.0, 1.0]]\nphi_bins = 0"),
        "/output/phi_bins",
    );
    assert!(bins.contains("between 1 and 1024"), "{bins}");
    let alone = single_problem(&with_windows("phi_bins = 16"), "/output/phi_bins");
    assert!(alone.contains("applies to particle_windows"), "{alone}");
    let unknown = parse_error(&with_windows("particle_window = [[0.0, 1.0]]"));
    assert_eq!(unknown.0, "/output/particle_window");
}

/// A `t_end` so short that the auto step cannot fit whole steps into it without `1/Δt`
/// overflowing is refused up front (schemathesis found `t_end = 5e-324` running one step of
/// Δt = 5e-324 to a NaN divergence); the shortest allowed one validates.
#[test]
fn a_vanishing_t_end_is_refused_and_the_shortest_allowed_one_validates() {
    for tiny in ["5e-324", "1e-300", "9e-7"] {
        let text = base_with("t_end = 2.0", &format!("t_end = {tiny}"));
        let message = problems(&text)
            .into_iter()
            .find(|p| p.pointer == "/run/t_end")
            .unwrap_or_else(|| panic!("t_end = {tiny} accepted"))
            .message;
        assert!(message.contains("1e-6 <= t_end"), "{message}");
    }
    let shortest = format!(
        "t_end = {:e}\nsample_every = 1e-6",
        shearflow_api::MIN_T_END
    );
    resolve(&base_with("t_end = 2.0", &shortest));
}

/// Above MAX_DE_WITH_PARTICLES a viscoelastic case with particles, explicit or random, is
/// refused at /fluid/de (the conformation form loses positive definiteness near a particle:
/// docs/case-format.md, "The extremes"); without particles, or at the limit, it is not.
#[test]
fn high_deborah_numbers_with_particles_are_refused() {
    use shearflow_api::MAX_DE_WITH_PARTICLES;
    let particle = "\n[[particles]]\na = 0.16\nb = 0.04\nposition = [0.5, 0.0, 0.5]\norientation = [1, 0, 0]\n";
    let random = "\n[random_particles]\ncount = 3\na = 0.16\nb = 0.04\nseed = 1\n";
    let de = |fluid: &str, de: f64, extra: &str| {
        with_fluid(&fluid.replace("DE", &format!("{de}"))) + extra
    };
    let giesekus = "model = \"giesekus\"\nde = DE\nalpha = 0.2\neta_r = 0.091";
    let oldroyd = "model = \"oldroyd-b\"\nde = DE\neta_r = 0.091";
    for fluid in [giesekus, oldroyd] {
        for extra in [particle, random] {
            let message = single_problem(&de(fluid, 4.5, extra), "/fluid/de");
            assert!(message.contains("loses positive definiteness"), "{message}");
            assert!(message.contains("de <= 4"), "{message}");
            assert!(message.contains("formulation = \"log\""), "{message}");
            resolve(&de(fluid, MAX_DE_WITH_PARTICLES, extra));
        }
        resolve(&de(fluid, 100.0, ""));
        // the log form keeps B positive definite: the limit is not its
        let log = format!("{fluid}\nformulation = \"log\"");
        resolve(&de(&log, 100.0, particle));
    }
}
