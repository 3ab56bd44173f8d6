//! The crate's one dependency order (`docs/ARCHITECTURE.md`, "Layers"), read from the
//! source: every `crate::` path outside a unit-test module names a module of the same
//! layer or a lower one, and the modules' graph has no circle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layers, lowest first. A module may use its own layer and the ones before it.
const LAYERS: &[(&str, &[&str])] = &[
    (
        "leaves",
        &[
            "model", "drivers", "clock", "fault", "figure", "readable", "rt",
        ],
    ),
    (
        "domain",
        &[
            "servo",
            "task",
            "outer",
            "mpc",
            "outputs",
            "telemetry",
            "events",
        ],
    ),
    ("config", &["config"]),
    (
        "runtime",
        &[
            "control",
            "app",
            "sim",
            "daemon",
            "experiment",
            "console",
            "perf",
            "logging",
            "misses",
            "plot",
            "identify",
        ],
    ),
    ("cli", &["cli", "App"]),
];

fn layer_of(module: &str) -> Option<usize> {
    LAYERS.iter().position(|(_, ms)| ms.contains(&module))
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src is readable") {
        let path = entry.expect("a directory entry").path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The code of `text` that the crate itself runs: comments and the trailing unit-test
/// module dropped, line numbers kept.
fn code_lines(text: &str) -> Vec<(usize, &str)> {
    let end = text
        .find("#[cfg(test)]\nmod tests")
        .or_else(|| text.find("#[cfg(test)]\npub(crate) mod fixture"))
        .unwrap_or(text.len());
    text[..end]
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split("//").next().unwrap_or("")))
        .collect()
}

/// The top-level modules `line` names through `crate::`.
fn named(line: &str) -> Vec<&str> {
    line.match_indices("crate::")
        .filter(|(i, _)| {
            // `evompc_model::` or `$crate::` are other crates; `pub(crate)` is no path.
            !line[..*i].ends_with(|c: char| c.is_alphanumeric() || c == '_' || c == '$')
        })
        .filter_map(|(i, m)| {
            let rest = &line[i + m.len()..];
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                .unwrap_or(rest.len());
            (end > 0).then(|| &rest[..end])
        })
        .collect()
}

/// The top-level modules a grouped import names (`use crate::{config::Config, mpc::{a, b}}`,
/// over as many lines as it takes), each with the line its group opens on.
fn grouped(code: &[(usize, &str)]) -> Vec<(usize, String)> {
    let text: String = code.iter().map(|(_, l)| format!("{l}\n")).collect();
    let line_at = |byte: usize| code[text[..byte].matches('\n').count()].0;
    let mut out = Vec::new();
    for (i, m) in text.match_indices("crate::{") {
        if text[..i].ends_with(|c: char| c.is_alphanumeric() || c == '_' || c == '$') {
            continue;
        }
        let body = &text[i + m.len()..];
        let (mut depth, mut item_start, mut items) = (0usize, 0usize, Vec::new());
        for (j, c) in body.char_indices() {
            match c {
                '{' => depth += 1,
                '}' if depth == 0 => {
                    items.push(&body[item_start..j]);
                    break;
                }
                '}' => depth -= 1,
                ',' if depth == 0 => {
                    items.push(&body[item_start..j]);
                    item_start = j + 1;
                }
                _ => {}
            }
        }
        for item in items {
            let item = item.trim();
            let end = item
                .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                .unwrap_or(item.len());
            if end > 0 {
                out.push((line_at(i), item[..end].to_string()));
            }
        }
    }
    out
}

/// The circles of `graph`, each as `a → b → a`: depth-first search for a back edge.
fn circles(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<String> {
    fn visit(
        m: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
        circles: &mut Vec<String>,
    ) {
        if let Some(at) = path.iter().position(|p| p == m) {
            let mut c = path[at..].to_vec();
            c.push(m.to_string());
            circles.push(c.join(" → "));
            return;
        }
        if !done.insert(m.to_string()) {
            return;
        }
        path.push(m.to_string());
        for next in graph.get(m).into_iter().flatten() {
            visit(next, graph, path, done, circles);
        }
        path.pop();
    }
    let (mut done, mut circles) = (BTreeSet::new(), Vec::new());
    for m in graph.keys() {
        visit(m, graph, &mut Vec::new(), &mut done, &mut circles);
    }
    circles
}

#[test]
fn no_module_imports_with_a_glob_outside_its_tests_and_preludes() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    let mut globs = Vec::new();
    for file in files.iter().filter(|f| !f.ends_with("tests.rs")) {
        let text = std::fs::read_to_string(file).expect("a source file");
        for (n, line) in code_lines(&text) {
            let l = line.trim();
            let an_import = ["use ", "pub use ", "pub(crate) use "]
                .iter()
                .any(|p| l.starts_with(p));
            if an_import && l.ends_with("::*;") && !l.ends_with("prelude::*;") {
                globs.push(format!("{}:{n}: {l}", file.display()));
            }
        }
    }
    assert!(
        globs.is_empty(),
        "glob imports name nothing a reader can follow:\n{}",
        globs.join("\n")
    );
}

#[test]
fn a_grouped_import_names_every_module_in_it() {
    let code = [
        (3, "use crate::{config::Config, mpc::{a, b},"),
        (4, "    telemetry};"),
        (5, "macro_rules! m { () => { $crate::{no} } }"),
    ];
    let found = grouped(&code);
    let names: Vec<&str> = found.iter().map(|(_, m)| m.as_str()).collect();
    assert_eq!(names, ["config", "mpc", "telemetry"]);
    assert!(found.iter().all(|(l, _)| *l == 3), "{found:?}");
}

#[test]
fn every_module_uses_only_its_own_layer_or_lower_ones_and_there_is_no_circle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    files.sort();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    let mut wrong = Vec::new();
    for file in &files {
        let rel = file.strip_prefix(&src).expect("under src");
        let first = rel.components().next().expect("a path");
        let module = first
            .as_os_str()
            .to_str()
            .expect("UTF-8")
            .trim_end_matches(".rs")
            .to_string();
        // The binary, the crate root, and unit-test modules of their own files.
        if module == "lib" || module == "main" || file.ends_with("tests.rs") {
            continue;
        }
        let Some(own) = layer_of(&module) else {
            wrong.push(format!(
                "{}: module `{module}` is in no layer; add it to LAYERS and to the \
                 dependency order in docs/ARCHITECTURE.md",
                rel.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(file).expect("a source file");
        let code = code_lines(&text);
        let uses = code
            .iter()
            .flat_map(|(n, line)| named(line).into_iter().map(|t| (*n, t.to_string())))
            .chain(grouped(&code));
        for (n, target) in uses {
            let target = target.as_str();
            {
                if target == module || target == "self" || target == "super" {
                    continue;
                }
                graph
                    .entry(module.clone())
                    .or_default()
                    .insert(target.to_string());
                match layer_of(target) {
                    Some(t) if t <= own => {}
                    Some(t) => wrong.push(format!(
                        "{}:{n}: `{module}` ({}) uses `crate::{target}` ({}), a higher layer",
                        rel.display(),
                        LAYERS[own].0,
                        LAYERS[t].0
                    )),
                    None => wrong.push(format!(
                        "{}:{n}: `crate::{target}` is in no layer",
                        rel.display()
                    )),
                }
            }
        }
    }
    let circles = circles(&graph);
    wrong.extend(circles.into_iter().map(|c| format!("circle: {c}")));
    assert!(
        wrong.is_empty(),
        "the dependency order is broken:\n  {}",
        wrong.join("\n  ")
    );
}

#[test]
fn the_reader_sees_paths_and_skips_other_crates() {
    assert_eq!(named("use crate::mpc::{Limits, Status};"), ["mpc"]);
    assert_eq!(
        named("let x = crate::config::plants::Registry::builtin(); crate::rt::lock()"),
        ["config", "rt"]
    );
    assert!(named("use evompc_model::Model; pub(crate) fn f() {}").is_empty());
    assert!(named("$crate::x").is_empty());
    let text = "use crate::a;\n// use crate::b;\n#[cfg(test)]\nmod tests {\nuse crate::c;\n}\n";
    let seen: Vec<&str> = code_lines(text)
        .into_iter()
        .flat_map(|(_, l)| named(l))
        .collect();
    assert_eq!(seen, ["a"]);
}
