//! Records the git commit and dirty flag of the source tree for provenance.

use std::process::Command;

/// The paths of the code: what the dirty flag looks at, and what reruns this script.
const CODE: [&str; 10] = [
    "api",
    "solver",
    "runner",
    "protocol",
    "server",
    "worker",
    "cli",
    "migrations",
    "Cargo.toml",
    "Cargo.lock",
];

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    // Dirty means: a tracked file of the code ([`CODE`]) differs from HEAD. Documentation and
    // validation archives do not make a build dirty.
    let specs: Vec<String> = CODE.iter().map(|p| format!(":(top){p}")).collect();
    let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    status.extend(specs.iter().map(String::as_str));
    let dirty = git(&status).map(|s| !s.is_empty()).unwrap_or(false);
    println!("cargo:rustc-env=SHEARFLOW_GIT_COMMIT={commit}");
    println!("cargo:rustc-env=SHEARFLOW_GIT_DIRTY={dirty}");
    let profile = std::env::var("PROFILE").unwrap_or_else(|_| "unknown".into());
    println!("cargo:rustc-env=SHEARFLOW_BUILD_PROFILE={profile}");
    // HEAD lives in the git directory, which in a worktree is not `top/.git` (there `.git` is
    // a file): ask git where it is. The branch ref lives in the common directory. A path that
    // does not exist would make cargo rerun this script every time. The index is NOT watched:
    // every git command (even `git status`) rewrites it, and each rerun rebuilds this crate and
    // everything above it; an edit that changes the dirty flag touches a watched source file.
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        println!("cargo:rerun-if-changed={dir}/HEAD");
    }
    if let (Some(common), Some(head)) = (
        git(&["rev-parse", "--path-format=absolute", "--git-common-dir"]),
        git(&["symbolic-ref", "-q", "HEAD"]),
    ) {
        println!("cargo:rerun-if-changed={common}/{head}");
    }
    // The dirty flag depends on the tracked sources themselves: an edit that is not staged
    // changes neither HEAD nor the index, so watch the workspace's source directories too.
    if let Some(top) = git(&["rev-parse", "--show-toplevel"]) {
        for part in CODE {
            println!("cargo:rerun-if-changed={top}/{part}");
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
}
