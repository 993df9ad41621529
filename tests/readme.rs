//! The README's and docs' commands stay true: every `dce ...` line of their sh blocks names a
//! command and flags that exist, and the five-minute tour runs end to end on a small log.

use std::path::Path;

use crate::support::*;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `dce` command lines of the sh blocks of a markdown file (continuation lines joined).
fn dce_lines(markdown: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_sh = false;
    let mut pending = String::new();
    for line in markdown.lines() {
        let t = line.trim();
        if t.starts_with("```") {
            in_sh = t == "```sh";
            continue;
        }
        if !in_sh {
            continue;
        }
        let code = t.split(" #").next().unwrap_or("").trim();
        if !pending.is_empty() {
            pending.push(' ');
            pending.push_str(code.trim_end_matches('\\'));
        } else if code.starts_with("dce ") {
            pending = code.trim_end_matches('\\').to_string();
        }
        if !pending.is_empty() && !code.ends_with('\\') {
            out.push(std::mem::take(&mut pending));
        }
    }
    out
}

#[test]
fn every_dce_command_in_the_docs_names_real_flags() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![root.join("README.md")];
    for e in std::fs::read_dir(root.join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            files.push(p);
        }
    }
    let mut checked = 0;
    for file in &files {
        let text = std::fs::read_to_string(file).unwrap();
        for line in dce_lines(&text) {
            let words: Vec<&str> = line.split_whitespace().collect();
            // The subcommand path: the words after `dce` up to the first non-name.
            let mut cmd: Vec<&str> = Vec::new();
            for w in &words[1..] {
                if w.starts_with('-') || w.contains('.') || w.contains('/') || w.contains('[') {
                    break;
                }
                cmd.push(w);
                if !matches!(*w, "dataset") {
                    break;
                }
            }
            if cfg!(not(feature = "rerun")) && cmd == ["view"] {
                continue;
            }
            let mut help_args = cmd.clone();
            help_args.push("--help");
            let (code, help, err) = dce(&help_args);
            assert_eq!(
                code,
                0,
                "{}: `{line}`: dce {} --help failed: {err}",
                file.display(),
                cmd.join(" ")
            );
            for w in &words[1..] {
                let flag =
                    w.trim_matches(|c| c == '[' || c == ']' || c == '|' || c == '(' || c == ')');
                let flag = flag.split('=').next().unwrap_or(flag);
                if flag.starts_with("--") && flag.len() > 2 {
                    assert!(
                        help.contains(flag),
                        "{}: `{line}`: dce {} has no {flag}",
                        file.display(),
                        cmd.join(" ")
                    );
                }
            }
            checked += 1;
        }
    }
    assert!(checked >= 20, "only {checked} command lines found");
}

#[test]
fn the_tour_runs_end_to_end_on_a_small_log() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    let run = |args: &[&str]| {
        let (code, out, err) = dce(args);
        assert!(code == 0, "dce {}: exit {code}: {err}", args.join(" "));
        out
    };
    run(&[
        "-q",
        "synth",
        s(&p("scenes.mcap")),
        "--frames",
        "16",
        "--width",
        "64",
        "--height",
        "48",
        "--seed",
        "1",
        "--noise",
    ]);
    assert!(run(&["info", s(&p("scenes.mcap"))]).contains("/camera/depth/image_raw"));
    run(&[
        "-q",
        "collide",
        s(&p("scenes.mcap")),
        s(&p("collided.mcap")),
        "--robot-radius",
        "0.2",
    ]);
    run(&[
        "-q",
        "train",
        s(&p("collided.mcap")),
        "--model",
        "dce",
        "--latent",
        "4",
        "--preset",
        "64x48",
        "--out",
        s(&p("dce.safetensors")),
        "--time-budget",
        "3s",
        "--eval-every",
        "2",
        "--keep-best",
        "--metrics",
        s(&p("dce.jsonl")),
        "--batch",
        "4",
    ]);
    run(&[
        "-q",
        "curves",
        s(&p("dce.jsonl")),
        "-o",
        s(&p("curves.png")),
    ]);
    assert!(p("curves.png").exists());
    run(&[
        "-q",
        "synth",
        s(&p("calib.mcap")),
        "--frames",
        "8",
        "--width",
        "64",
        "--height",
        "48",
        "--seed",
        "2",
        "--noise",
    ]);
    run(&[
        "-q",
        "collide",
        s(&p("calib.mcap")),
        s(&p("calib-c.mcap")),
        "--robot-radius",
        "0.2",
    ]);
    run(&[
        "-q",
        "calibrate",
        s(&p("dce.safetensors")),
        s(&p("calib-c.mcap")),
        "-o",
        s(&p("dce-cal.safetensors")),
        // The tour's 200 frames allow 5 %; these 8 allow 20 % at most (ceil(1 / alpha) - 1).
        "--alpha",
        "0.2",
    ]);
    run(&[
        "-q",
        "encode",
        s(&p("collided.mcap")),
        s(&p("encoded.mcap")),
        "--model",
        s(&p("dce-cal.safetensors")),
        "--conservative",
    ]);
    let tables = run(&[
        "-q",
        "score",
        s(&p("collided.mcap")),
        "--models",
        s(&p("dce-cal.safetensors")),
        "--all",
        "--latent-dims",
        "32",
        "--markdown",
        s(&p("score.md")),
    ]);
    assert!(tables.contains("dce+margins"), "{tables}");
    #[cfg(feature = "rerun")]
    {
        run(&[
            "-q",
            "view",
            s(&p("collided.mcap")),
            "--model",
            s(&p("dce-cal.safetensors")),
            "--save",
            s(&p("tour.rrd")),
        ]);
        assert!(p("tour.rrd").exists());
    }
    // Completions and man pages come from the same definitions.
    assert!(run(&["completions", "bash"]).contains("calibrate"));
    run(&["-q", "man", "--out", s(&p("man"))]);
    let page = std::fs::read_to_string(p("man").join("dce-calibrate.1")).unwrap();
    assert!(page.contains(".TH") && page.contains("alpha"), "{page}");
}
