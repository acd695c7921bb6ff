//! The help screens a new user reads first: `mcr --help` lists every command on one short line,
//! as cargo's and ripgrep's do, and each command's own `--help` carries its paragraph.

use std::process::Command;

fn help(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_mcr")).args(args).output().expect("mcr runs");
    assert!(out.status.success(), "mcr {args:?} failed");
    String::from_utf8(out.stdout).expect("utf-8")
}

#[test]
fn the_command_list_fits_a_screen_and_each_command_explains_itself() {
    let top = help(&["--help"]);
    let list: Vec<&str> = top
        .lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .collect();
    assert!(list.len() >= 18, "{top}");
    for line in &list {
        // "  name   summary": a command's whole entry on one line of an 80-column terminal.
        assert!(line.starts_with("  ") && !line.starts_with("    "), "wrapped: {line:?}\n{top}");
        assert!(line.chars().count() <= 80, "{} characters: {line:?}", line.chars().count());
    }
    assert!(top.lines().count() <= 40, "mcr --help is {} lines:\n{top}", top.lines().count());
    let widest = top.lines().map(|l| l.chars().count()).max().unwrap_or(0);
    assert!(widest <= 80, "mcr --help has a line of {widest} characters:\n{top}");
    let run = help(&["run", "--help"]);
    assert!(
        run.contains("Stops the arm (zero command) when a stream goes stale"),
        "the paragraph moved out of `mcr run --help`:\n{run}"
    );
}
