//! scripts/install.sh: an installed mcr runs with this machine's cache and the checkout out of
//! sight (a mount namespace lays empty folders over both), from any working directory, on its
//! own libraries and configs; and a config that is nowhere says where it was looked for.

use std::path::Path;
use std::process::Command;

use super::common::repo;

/// `mcr ARGS` from the prefix, in `/`, with the venv and the checkout hidden.
fn installed(prefix: &Path, args: &str) -> std::process::Output {
    let venv = repo().join(".venv").canonicalize().expect("the venv (scripts/setup.sh)");
    let hide = |p: &Path| format!("mount -t tmpfs none '{}'", p.display());
    let script = format!(
        "{} && {} && cd / && '{}/bin/mcr' {args}",
        hide(&venv),
        hide(&repo()),
        prefix.display()
    );
    Command::new("unshare")
        .args(["-m", "sh", "-c", &script])
        .env("RUST_LOG", "mcr=info")
        .output()
        .expect("unshare runs")
}

fn text(out: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

#[test]
fn an_install_runs_without_the_cache_or_the_checkout_from_any_directory() {
    let dir = tempfile::tempdir().expect("tempdir");
    let prefix = dir.path().join("mcr");
    let out = Command::new(repo().join("scripts/install.sh"))
        .arg(&prefix)
        .output()
        .expect("install.sh runs");
    assert!(out.status.success(), "install.sh failed:\n{}", text(&out));

    // libmujoco, rendering and the default calibration files (calib/d435i.toml, home.toml).
    let sim = installed(&prefix, "bench sim --seconds 0.2");
    let said = text(&sim);
    assert!(sim.status.success() && said.contains("closed loop, lift"), "{said}");
    assert!(
        said.contains(&format!("using {}/share/mcr/calib/d435i.toml", prefix.display())),
        "not the install's calibration:\n{said}"
    );
    // libtorch, running a network.
    let policy =
        installed(&prefix, "bench policy --backbone resnet18 --runs 1 --warmup 0 --threads 1");
    assert!(policy.status.success() && text(&policy).contains("total"), "{}", text(&policy));

    // A config that is nowhere: where it was looked for and what to do, the cause said once.
    let missing = text(&installed(&prefix, "sim --config nowhere/sim.toml"));
    assert!(
        missing.contains("cannot find nowhere/sim.toml in the working directory (/)")
            && missing.contains("MCR_HOME"),
        "{missing}"
    );
    assert!(
        missing.contains(&format!("{}/share/mcr", prefix.display())),
        "the install's folder is not among those searched:\n{missing}"
    );
    let absent = text(&installed(&prefix, "sim --config /nowhere/sim.toml"));
    assert_eq!(
        absent.matches("No such file or directory").count(),
        1,
        "the cause is not said exactly once:\n{absent}"
    );
}
