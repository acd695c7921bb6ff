//! `scripts/paper_table.py`, which turns the table's rollouts into the published figures: Wilson
//! intervals, the pairs they separate, and centricity's correlation with success across encoders
//! within each task (what the paper's R = 0.93 measures), on runs whose answers are known.

use std::path::Path;
use std::process::Command;

use super::common::{repo, venv_python};

/// `trials.jsonl` with `k` successes of 30 and a centricity file, as paper-table.sh leaves them.
fn cell(out: &Path, encoder: &str, task: &str, k: usize, centricity: f64) {
    let run = out.join(encoder).join(task);
    std::fs::create_dir_all(run.join("eval")).expect("mkdir");
    std::fs::create_dir_all(run.join("centricity")).expect("mkdir");
    let trials: String = (0..30).map(|i| format!("{{\"success\": {}}}\n", i < k)).collect();
    std::fs::write(run.join("eval/trials.jsonl"), trials).expect("trials");
    std::fs::write(run.join("centricity/centricity.json"), format!("{{\"mean\": {centricity}}}"))
        .expect("centricity");
}

/// Runs the script on `dir`'s runs for `names`, its plot at `png`; its printed table.
fn table(dir: &Path, png: &Path, names: &[&str]) -> String {
    let out = Command::new(venv_python())
        .arg(repo().join("scripts/paper_table.py"))
        .arg(dir)
        .arg(png)
        .args(names)
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn the_table_script_gives_wilson_intervals_and_correlates_centricity_across_encoders_per_task() {
    let dir = tempfile::tempdir().expect("tempdir");
    // Lift: success rises with centricity; sweep: it falls. Over all six cells the two cancel
    // (the tasks' own difficulty), which is why the paper's R is taken across encoders.
    for (encoder, lift, sweep, centricity) in
        [("a", 3, 20, 0.1), ("b", 6, 10, 0.2), ("c", 9, 8, 0.3)]
    {
        cell(dir.path(), encoder, "lift", lift, centricity);
        cell(dir.path(), encoder, "sweep", sweep, centricity);
    }
    let png = dir.path().join("table.png");
    let text = table(dir.path(), &png, &["a", "b", "c"]);
    // Wilson 95 % for 8 / 30 is 14.2–44.5 %, for 20 / 30 49.0–80.8 % (Wilson's score interval, worked by hand).
    assert!(
        text.contains("| sweep | 20 / 30 (49–81 %) | 10 / 30 (19–51 %) | 8 / 30 (14–44 %) |"),
        "{text}"
    );
    assert!(text.contains("- sweep: a 20/30 vs c 8/30"), "{text}");
    assert!(!text.contains("lift: a 3/30 vs c 9/30"), "3 / 30 and 9 / 30 overlap:\n{text}");
    for line in [
        "- lift: R = 1.00 over 3 encoders",
        "- sweep: R = -0.93 over 3 encoders",
        "- each encoder's mean over the tasks: R = -0.79 over 3 encoders",
        "R = -0.23 over 6 cells",
    ] {
        assert!(text.contains(line), "no {line:?} in:\n{text}");
    }
    assert!(png.exists(), "no plot");
    // 23 / 60, 16 / 60 and 17 / 60 overlap: no total is separated.
    assert!(!text.contains("- total:"), "{text}");
}

/// Totals are compared like cells: 15 / 30 and 7 / 30 overlap on each task, 30 / 60 and 14 / 60
/// do not; an encoder missing a task gets no total (its sum would look like a worse encoder), and
/// one whose int8 encoder the guard refused says so; a correlation over values that do not vary
/// is said to be none, not printed as NaN.
#[test]
fn the_table_script_separates_totals_and_gives_none_for_a_partial_column() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (encoder, k) in [("d", 15), ("e", 7)] {
        cell(dir.path(), encoder, "lift", k, 0.1);
        cell(dir.path(), encoder, "sweep", k, 0.1);
    }
    cell(dir.path(), "partial", "lift", 15, 0.1);
    let int8 = dir.path().join("int8/sweep");
    std::fs::create_dir_all(&int8).expect("mkdir");
    std::fs::write(int8.join("refused.txt"), "error: the int8 encoder is refused: …")
        .expect("write");
    cell(dir.path(), "int8", "lift", 14, 0.1);
    let text = table(dir.path(), &dir.path().join("table.png"), &["d", "e", "partial", "int8"]);
    assert!(
        text.contains(
            "| sweep | 15 / 30 (33–67 %) | 7 / 30 (12–41 %) | – | refused by the int8 guard |"
        ),
        "{text}"
    );
    assert!(text.contains("- total: d 30/60 vs e 14/60"), "{text}");
    assert!(!text.contains("- lift: d") && !text.contains("- sweep: d"), "{text}");
    assert!(text.contains("| total | 30 / 60 (38–62 %) | 14 / 60 (14–35 %) | – | – |"), "{text}");
    assert!(text.contains("- every cell (this mostly measures the tasks, not the encoders): centricity or success the same in all 6 cells"), "{text}");
    assert!(text.contains("- lift: centricity or success the same in all 4 encoders"), "{text}");
    assert!(!text.contains("nan"), "{text}");
}

/// The whole table has eight columns (random, LfS, three ablations, two MCRs, int8): each gets a
/// colour of its own in the bars and in the legend, which wraps inside the plot instead of
/// running off its right edge.
#[test]
fn the_table_plot_gives_each_of_eight_encoders_its_own_colour_in_bars_and_legend() {
    let dir = tempfile::tempdir().expect("tempdir");
    let names = ["a", "b", "c", "d", "e", "f", "g", "h"];
    for name in names {
        cell(dir.path(), name, "lift", 20, 0.1);
    }
    let png = dir.path().join("table.png");
    table(dir.path(), &png, &names);
    let img = image::open(&png).expect("the plot is a PNG").to_rgb8();
    let mut whole = std::collections::HashMap::<[u8; 3], usize>::new();
    let mut legend = std::collections::HashMap::<[u8; 3], usize>::new();
    for (_, y, px) in img.enumerate_pixels() {
        *whole.entry(px.0).or_default() += 1;
        // The legend sits above the bars, and a 20 / 30 bar stops at two-thirds of the height.
        if y < img.height() / 4 {
            *legend.entry(px.0).or_default() += 1;
        }
    }
    // A 20 / 30 bar covers thousands of pixels; text, ticks and grid lines are white, black or
    // the grid's light grey.
    let bar_colours: Vec<[u8; 3]> = whole
        .into_iter()
        .filter(|(c, n)| *n > 1000 && ![[255; 3], [230; 3], [0; 3]].contains(c))
        .map(|(c, _)| c)
        .collect();
    assert_eq!(bar_colours.len(), names.len(), "bar colours {bar_colours:?}");
    for c in &bar_colours {
        // The legend's square is 13 × 13 pixels.
        assert!(legend.get(c).is_some_and(|n| *n >= 150), "colour {c:?} has no legend entry");
    }
}
