//! Fault injection: a real `valuerl` process is killed at every durable operation it makes
//! (`VALUERL_FAULT_AFTER_OPS=N` aborts it just before its N-th atomic write, rename or
//! removal, as `kill -9` would: no unwinding, no cleanup) during `dataset generate`,
//! `quality label` and `value annotate` (in-place rewrites of a dataset), `value train` and
//! `policy train`, and every 1 to 4 operations over a whole `valuerl run` of a tiny study.
//! After every kill:
//! - each output is either the old one or the complete new one, never a mixture;
//! - rerunning the same command (with `--resume` for training) finishes;
//! - the final result equals an uninterrupted run's, byte for byte.
//!
//! The counts of kill points are printed (`cargo test -p valuerl --test faults --
//! --nocapture`) and recorded in BENCHMARKS.md.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs the binary with `args`, aborted before its `fault`-th durable operation when given.
/// Returns whether it was aborted (an abort is a signal, so no exit code); a run that
/// finishes before reaching that operation must succeed.
fn run(args: &[&str], fault: Option<u64>) -> bool {
    let mut c = Command::new(env!("CARGO_BIN_EXE_valuerl"));
    c.args(args);
    match fault {
        Some(n) => c.env("VALUERL_FAULT_AFTER_OPS", n.to_string()),
        None => c.env_remove("VALUERL_FAULT_AFTER_OPS"),
    };
    let out = c.output().expect("run valuerl");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "valuerl {args:?}: {stderr}");
    if out.status.success() {
        return false;
    }
    assert!(
        fault.is_some() && stderr.contains("fault injection"),
        "valuerl {args:?} failed without a fault: {stderr}"
    );
    true
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `root` (lock files excluded: beside it, and an ensemble's members' in
/// `members/`, holding a pid), by relative path, with its bytes; `skip` names files whose
/// bytes vary between runs by design (timings).
fn tree(root: &Path, skip: &[&str]) -> BTreeMap<PathBuf, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, skip: &[&str], out: &mut BTreeMap<PathBuf, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            let rel = p.strip_prefix(root).unwrap().to_path_buf();
            let name = p.file_name().unwrap().to_string_lossy();
            if name.starts_with('.') && name.ends_with(".lock") {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, skip, out);
            } else if skip.iter().any(|k| rel == Path::new(k)) {
                out.insert(rel, Vec::new());
            } else {
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    if root.exists() {
        walk(root, root, skip, &mut out);
    }
    out
}

/// Kills `args` (which write `out`) at every durable operation in turn, starting each time
/// from a copy of `before` (or nothing); after each kill `out` must equal `before` or
/// `after`, and rerunning `rerun` must give `after`. Returns the number of kill points.
fn kill_everywhere(
    work: &Path,
    name: &str,
    before: Option<&Path>,
    after: &BTreeMap<PathBuf, Vec<u8>>,
    skip: &[&str],
    command: &dyn Fn(&Path) -> Vec<String>,
    rerun: &dyn Fn(&Path) -> Vec<String>,
) -> u64 {
    let old = before.map(|b| tree(b, skip)).unwrap_or_default();
    for n in 1.. {
        let out = work.join(format!("{name}-{n}"));
        if let Some(b) = before {
            valuerl_fs::copy_tree(b, &out).unwrap();
        }
        let args = command(&out);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        if !run(&args, Some(n)) {
            assert_eq!(&tree(&out, skip), after, "{name}: the run without a kill");
            return n - 1;
        }
        if before.is_some() {
            // A reader finds the old or the new dataset (completing a commit caught between
            // its two renames).
            assert!(!run(&["dataset", "inspect", s(&out)], None));
        }
        let left = tree(&out, skip);
        assert!(
            left == old || left == *after || before.is_none() && is_partial_run(&left),
            "{name}: killed before operation {n}, {} holds neither the old nor the new output: {:?}",
            out.display(),
            left.keys().collect::<Vec<_>>()
        );
        let again = rerun(&out);
        let again: Vec<&str> = again.iter().map(String::as_str).collect();
        assert!(!run(&again, None));
        assert_eq!(
            &tree(&out, skip),
            after,
            "{name}: rerun after a kill before operation {n} differs from an uninterrupted run"
        );
        std::fs::remove_dir_all(&out).unwrap();
    }
    unreachable!()
}

/// A training run directory interrupted before it finished: no final weights, and any
/// checkpoint complete; for an ensemble (`members/m/`), no `policy.json` yet and every
/// member's directory finished or such a partial run.
fn is_partial_run(t: &BTreeMap<PathBuf, Vec<u8>>) -> bool {
    let has = |p: &str| t.contains_key(Path::new(p));
    let partial = |at: &str| {
        !has(&format!("{at}model.safetensors"))
            && (!has(&format!("{at}checkpoint/state.json"))
                || has(&format!("{at}checkpoint/model.safetensors"))
                    && has(&format!("{at}checkpoint/optimizer.safetensors")))
    };
    let members: std::collections::BTreeSet<String> = t
        .keys()
        .filter_map(|k| {
            let mut c = k.components();
            (c.next()?.as_os_str() == "members").then(|| {
                c.next()
                    .map(|m| m.as_os_str().to_string_lossy().into_owned())
            })?
        })
        .collect();
    if members.is_empty() {
        return partial("");
    }
    !has("policy.json")
        && members.iter().all(|m| {
            let at = format!("members/{m}/");
            has(&format!("{at}model.safetensors")) || partial(&at)
        })
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn kills_at_every_durable_operation_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path();
    let gen = |out: &Path, seed: &str| {
        strings(&[
            "dataset",
            "generate",
            "--task",
            "chip-insertion",
            "--episodes",
            "3",
            "--mix",
            "expert=0.5,novice=0.5",
            "--seed",
            seed,
            "--threads",
            "1",
            "--overwrite",
            "--out",
            s(out),
        ])
    };
    // generate: over an existing dataset (seed 1), which must survive any kill whole.
    let (old, new) = (w.join("old"), w.join("new"));
    assert!(!run(
        &gen(&old, "1")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    assert!(!run(
        &gen(&new, "3")
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    let new_tree = tree(&new, &[]);
    let g = kill_everywhere(
        w,
        "generate",
        Some(&old),
        &new_tree,
        &[],
        &|o| gen(o, "3"),
        &|o| gen(o, "3"),
    );

    // quality label: an in-place rewrite adding a column to `new`.
    let label = |ds: &Path| {
        strings(&[
            "quality",
            "label",
            "--dataset",
            s(ds),
            "--value-column",
            "ground-truth",
            "--preset",
            "strict",
        ])
    };
    let labelled = w.join("labelled");
    valuerl_fs::copy_tree(&new, &labelled).unwrap();
    assert!(!run(
        &label(&labelled)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    let labelled_tree = tree(&labelled, &[]);
    let l = kill_everywhere(w, "label", Some(&new), &labelled_tree, &[], &label, &label);

    // value train, then policy train, each resumed after the kill.
    let cfg = w.join("ckpt.json");
    std::fs::write(&cfg, r#"{"train": {"checkpoint_every": 1}}"#).unwrap();
    let value = |out: &Path, resume: bool| {
        let mut a = strings(&[
            "value",
            "train",
            "--dataset",
            s(&labelled),
            "--preset",
            "tiny",
            "--steps",
            "10",
            "--config",
            s(&cfg),
            "--out",
            s(out),
        ]);
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let timing = ["metrics.jsonl"];
    let vref = w.join("value-ref");
    assert!(!run(
        &value(&vref, false)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    let v = kill_everywhere(
        w,
        "value",
        None,
        &tree(&vref, &timing),
        &timing,
        &|o| value(o, false),
        &|o| value(o, true),
    );
    // value annotate: an in-place rewrite adding the value columns to a copy of `new`.
    let annotate = |ds: &Path| {
        strings(&[
            "value",
            "annotate",
            "--model",
            s(&vref),
            "--dataset",
            s(ds),
            "--every",
            "20",
        ])
    };
    let annotated = w.join("annotated");
    valuerl_fs::copy_tree(&new, &annotated).unwrap();
    assert!(!run(
        &annotate(&annotated)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    let a = kill_everywhere(
        w,
        "annotate",
        Some(&new),
        &tree(&annotated, &[]),
        &[],
        &annotate,
        &annotate,
    );
    // Two networks of 5 steps (the `tiny` preset trains an ensemble; its members are runs of
    // their own under `members/`).
    let pcfg = w.join("policy-ckpt.json");
    std::fs::write(
        &pcfg,
        r#"{"train": {"checkpoint_every": 1}, "model": {"members": 2}}"#,
    )
    .unwrap();
    let policy_timing = ["members/0/metrics.jsonl", "members/1/metrics.jsonl"];
    let policy = |out: &Path, resume: bool| {
        let mut a = strings(&[
            "policy",
            "train",
            "--dataset",
            s(&labelled),
            "--variant",
            "vg-strict",
            "--preset",
            "tiny",
            "--steps",
            "5",
            "--config",
            s(&pcfg),
            "--out",
            s(out),
        ]);
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let pref = w.join("policy-ref");
    assert!(!run(
        &policy(&pref, false)
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        None
    ));
    let p = kill_everywhere(
        w,
        "policy",
        None,
        &tree(&pref, &policy_timing),
        &policy_timing,
        &|o| policy(o, false),
        &|o| policy(o, true),
    );
    eprintln!(
        "kill points: generate {g}, quality label {l}, value train {v}, value annotate {a}, \
         policy train {p} ({} in all), zero losses",
        g + l + v + a + p
    );
    assert!(
        g >= 3 && l >= 3 && v >= 30 && a >= 3 && p >= 30,
        "{g} {l} {v} {a} {p}"
    );
}

/// A study small enough to run a few times in a test: one task, one data size, the short
/// history, VG-Strict, one online variant for one round.
const TINY_STUDY: &str = r#"
seed = 0
tasks = ["chip-insertion"]
episodes = [4]
mix = "expert=0.5,novice=0.5"
value_preset = "sim"
value_steps = 4
value_eval_episodes = 2
t_max = 1000.0
c_fail = 500.0
histories = ["short"]
policy_preset = "tiny"
policy_steps = 4
policy_seeds = 1
variants = ["vg-strict"]
eval_episodes = 2
online_variants = ["online-strict"]
online_rounds = 1
online_rollouts = 1
online_steps = 3
online_value_steps = 3
online_seeds = 1
"#;

/// A study run's outputs with the run directory's path replaced by `RUN`, without what
/// records time, paths or pids by design: `done.json` / `started.json` (wall time,
/// fingerprints of inputs that name paths), training logs, lock files (the holder's pid), and
/// the report's time table and timings.
fn study_outputs(out: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let by_design = |p: &Path| {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        matches!(name, "done.json" | "started.json" | "metrics.jsonl") || name.ends_with(".lock")
    };
    tree(out, &[])
        .into_iter()
        .filter(|(p, _)| !by_design(p))
        .map(|(p, bytes)| {
            let bytes = match String::from_utf8(bytes) {
                Ok(text) => {
                    let text = text.replace(s(out), "RUN");
                    let text = match p.to_str() {
                        Some("report/report.md") => {
                            text.split("## Time per stage").next().unwrap().to_string()
                        }
                        Some("report/report.json") => {
                            let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
                            v.as_object_mut().unwrap().remove("timings");
                            v.to_string()
                        }
                        _ => text,
                    };
                    text.into_bytes()
                }
                Err(e) => e.into_bytes(),
            };
            (p, bytes)
        })
        .collect()
}

/// `valuerl run` on a tiny study, killed before durable operation 1 and then every 1 to 4
/// operations further (a fixed seeded sequence, until a run finishes before its kill point, so
/// every stage is reached) and rerun: the rerun finishes and every output equals an
/// uninterrupted run's.
#[test]
fn a_killed_study_run_resumes_to_the_same_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let w = dir.path();
    let cfg = w.join("tiny.toml");
    std::fs::write(&cfg, TINY_STUDY).unwrap();
    let study = |out: &Path| strings(&["run", "--config", s(&cfg), "--out", s(out)]);
    let reference = w.join("reference");
    let a = study(&reference);
    assert!(!run(
        &a.iter().map(String::as_str).collect::<Vec<_>>(),
        None
    ));
    let want = study_outputs(&reference);
    let mut points = Vec::new();
    // The gaps between kill points: 1 to 4 operations each, from a fixed seed.
    let mut rng = valuerl_core::rng::stream_rng(0x5eed);
    let mut gap = move || rand::Rng::gen_range(&mut rng, 1..=4_u64);
    let mut n = 1;
    loop {
        let out = w.join(format!("killed-{n}"));
        let a = study(&out);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        if !run(&a, Some(n)) {
            break;
        }
        points.push(n);
        assert!(
            !run(&a, None),
            "the rerun after a kill before operation {n}"
        );
        let got = study_outputs(&out);
        let differ: Vec<&PathBuf> = want
            .keys()
            .chain(got.keys())
            .filter(|p| want.get(*p) != got.get(*p))
            .collect();
        assert!(
            differ.is_empty(),
            "killed before operation {n}, then rerun: these outputs differ from an \
             uninterrupted run's: {differ:?}"
        );
        std::fs::remove_dir_all(&out).unwrap();
        n += gap();
    }
    eprintln!(
        "valuerl run: killed before {} operations {points:?}, zero losses",
        points.len()
    );
    assert!(points.len() >= 30, "{points:?}");
}
