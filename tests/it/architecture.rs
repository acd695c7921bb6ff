//! The module order of ARCHITECTURE.md, held true: each module of `src/lib.rs` may use only the
//! modules above it (`crate::…` paths in its files), and the table lists them in that order.

use std::path::Path;

use super::common::repo;

/// `pub mod name;` lines of src/lib.rs, in order.
fn lib_order() -> Vec<String> {
    let text = std::fs::read_to_string(repo().join("src/lib.rs")).expect("src/lib.rs");
    text.lines()
        .filter_map(|l| l.trim().strip_prefix("pub mod ")?.strip_suffix(';').map(str::to_owned))
        .collect()
}

fn rust_files(path: &Path, out: &mut Vec<std::path::PathBuf>) {
    if path.is_dir() {
        for e in std::fs::read_dir(path).expect("dir") {
            rust_files(&e.expect("entry").path(), out);
        }
    } else if path.extension().is_some_and(|e| e == "rs") {
        out.push(path.to_owned());
    }
}

/// The modules a file names through `crate::`.
fn crate_uses(text: &str) -> Vec<String> {
    let mut found = Vec::new();
    for (i, _) in text.match_indices("crate::") {
        // `mcr::crate::` cannot occur; skip `$crate::` in macros.
        if text[..i].ends_with('$') {
            continue;
        }
        let rest = &text[i + "crate::".len()..];
        let name: String =
            rest.chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect();
        if let Some(group) = rest.strip_prefix('{') {
            // crate::{a, b::c}
            let group: String = group.chars().take_while(|c| *c != '}').collect();
            found.extend(
                group
                    .split(',')
                    .map(|p| p.trim().split("::").next().unwrap_or("").to_owned())
                    .filter(|s| !s.is_empty()),
            );
        } else if !name.is_empty() {
            found.push(name);
        }
    }
    found
}

#[test]
fn each_module_uses_only_the_modules_above_it() {
    let order = lib_order();
    assert!(order.len() > 10, "src/lib.rs lists {order:?}");
    let mut violations = Vec::new();
    for (rank, module) in order.iter().enumerate() {
        let (file, dir) =
            (repo().join("src").join(format!("{module}.rs")), repo().join("src").join(module));
        let mut files = Vec::new();
        rust_files(if dir.is_dir() { &dir } else { &file }, &mut files);
        assert!(!files.is_empty(), "no source for module {module}");
        for f in files {
            let text = std::fs::read_to_string(&f).expect("source");
            for used in crate_uses(&text) {
                match order.iter().position(|m| *m == used) {
                    Some(r) if r <= rank => {}
                    Some(_) => violations.push(format!(
                        "{} uses crate::{used}, which comes after {module}",
                        f.strip_prefix(repo()).unwrap_or(&f).display()
                    )),
                    None => violations.push(format!(
                        "{} uses crate::{used}, which src/lib.rs does not list",
                        f.strip_prefix(repo()).unwrap_or(&f).display()
                    )),
                }
            }
        }
    }
    assert!(violations.is_empty(), "module order broken:\n{}", violations.join("\n"));
}

#[test]
fn the_architecture_table_lists_the_modules_in_lib_order() {
    let text = std::fs::read_to_string(repo().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let table: Vec<String> = text
        .lines()
        .filter_map(|l| l.strip_prefix("| `")?.split('`').next().map(str::to_owned))
        .collect();
    assert_eq!(table, lib_order(), "ARCHITECTURE.md's module table and src/lib.rs disagree");
}

/// ARCHITECTURE.md's door table: each outside crate, and where in `src/` it may be used.
fn doors() -> Vec<(Vec<String>, Vec<String>)> {
    let text = std::fs::read_to_string(repo().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let rows = text
        .lines()
        .skip_while(|l| !l.starts_with("| outside crate |"))
        .skip(2)
        .take_while(|l| l.starts_with('|'));
    let list = |cell: &str| -> Vec<String> {
        cell.split(',').filter_map(|w| w.split_whitespace().next()).map(str::to_owned).collect()
    };
    rows.map(|row| {
        let cells: Vec<&str> = row.trim_matches('|').split('|').collect();
        (list(cells[0]), list(cells[1]))
    })
    .collect()
}

/// Whether `text` names `krate` as a path (`krate::…`), outside comments.
fn names_crate(text: &str, krate: &str) -> bool {
    text.lines().filter(|l| !l.trim_start().starts_with("//")).any(|line| {
        line.match_indices(&format!("{krate}::"))
            .any(|(i, _)| !line[..i].ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_'))
    })
}

#[test]
fn each_outside_crate_is_used_only_behind_its_door() {
    let doors = doors();
    assert!(doors.len() >= 6, "ARCHITECTURE.md's door table reads as {doors:?}");
    let mut files = Vec::new();
    rust_files(&repo().join("src"), &mut files);
    let mut violations = Vec::new();
    for (crates, places) in &doors {
        for place in places {
            assert!(
                repo().join("src").join(place).exists()
                    || repo().join("src").join(format!("{place}.rs")).exists(),
                "the door table names {place}, which src/ lacks"
            );
        }
        for krate in crates {
            let mut used = false;
            for f in &files {
                let rel = f
                    .strip_prefix(repo().join("src"))
                    .expect("under src")
                    .to_string_lossy()
                    .into_owned();
                if !names_crate(&std::fs::read_to_string(f).expect("source"), krate) {
                    continue;
                }
                used = true;
                let behind = places.iter().any(|p| {
                    rel == *p || rel == format!("{p}.rs") || rel.starts_with(&format!("{p}/"))
                });
                if !behind {
                    violations.push(format!("src/{rel} uses {krate}, whose door is {places:?}"));
                }
            }
            assert!(used, "the door table lists {krate}, which nothing in src/ uses");
        }
    }
    assert!(
        violations.is_empty(),
        "outside crates past their doors (ARCHITECTURE.md):\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_door_scanner_sees_paths_not_comments_or_longer_names() {
    assert!(names_crate("use tch::Tensor;", "tch"));
    assert!(names_crate("    let t = tch::no_grad(|| 1);", "tch"));
    assert!(!names_crate("// see tch::Tensor", "tch"));
    assert!(!names_crate("dispatch::run()", "tch"));
}

/// The relative links of a Markdown text (`[..](target)` and `![..](target)`), anchors cut off.
fn relative_links(text: &str) -> Vec<String> {
    text.match_indices("](")
        .filter_map(|(i, _)| text[i + 2..].split(')').next())
        .filter(|t| !t.contains("://") && !t.starts_with('#') && !t.starts_with("mailto:"))
        .map(|t| t.split('#').next().unwrap_or(t).to_owned())
        .collect()
}

#[test]
fn every_relative_link_in_the_readme_and_the_docs_points_at_a_file() {
    let mut pages = vec![repo().join("README.md"), repo().join("ARCHITECTURE.md")];
    for e in std::fs::read_dir(repo().join("docs")).expect("docs/") {
        let p = e.expect("entry").path();
        if p.extension().is_some_and(|x| x == "md") {
            pages.push(p);
        }
    }
    let mut broken = Vec::new();
    let mut seen = 0;
    for page in &pages {
        let text = std::fs::read_to_string(page).expect("page");
        for link in relative_links(&text) {
            seen += 1;
            if !page.parent().expect("folder").join(&link).exists() {
                broken.push(format!(
                    "{}: {link}",
                    page.strip_prefix(repo()).unwrap_or(page).display()
                ));
            }
        }
    }
    assert!(seen >= 10, "only {seen} relative links found: is the scanner broken?");
    assert!(broken.is_empty(), "links to files that do not exist:\n{}", broken.join("\n"));
}

#[test]
fn the_link_scanner_cuts_anchors_and_skips_urls() {
    let links =
        relative_links("see [a](docs/a.md#part), ![p](p.png), [w](https://x.org/y) and [s](#here)");
    assert_eq!(links, ["docs/a.md", "p.png"]);
}

#[test]
fn the_use_scanner_sees_what_it_must() {
    let uses = crate_uses("use crate::ros::RosLink;\nuse crate::{msg, wire::Outbound};\nlet x = crate::stats::f(); $crate::y");
    assert_eq!(uses, ["ros", "msg", "wire", "stats"]);
}
