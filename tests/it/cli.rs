//! The command-line contracts of README.md ("Command-line contracts"), driven through the built
//! binary: exit codes, one-line errors, JSON shapes.

use std::path::PathBuf;
use std::process::{Command, Output};

pub fn dashpose(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dashpose"))
        .args(args)
        .output()
        .expect("the dashpose binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The shared real data, if present; prints why a test skips when it is not.
pub fn shared_data() -> Option<PathBuf> {
    let dir = dashpose::dataset::shared_data_dir();
    if dir.is_none() {
        eprintln!("skipping: shared data not found at ../shared/data (set DASHPOSE_DATA)");
    }
    dir
}

#[test]
fn eval_refuses_an_unknown_mode_with_exit_2() {
    let o = dashpose(&["eval", "--sequence", ".", "--mode", "magic"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains("unknown mode `magic`") && e.contains("epi-ransac"),
        "{e}"
    );
    assert_eq!(e.trim().lines().count(), 1, "one-line error: {e}");
}

#[test]
fn eval_names_a_missing_sequence_folder() {
    let o = dashpose(&["eval", "--sequence", "/nonexistent/seq"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/nonexistent/seq"), "{}", stderr(&o));
}

/// Each numeric eval option outside its range is an exit-2 one-line error naming the option.
fn assert_eval_refuses(flag: &str, bads: &[&str], message: &str) {
    for bad in bads {
        let o = dashpose(&["eval", "--sequence", ".", flag, bad]);
        assert_eq!(o.status.code(), Some(2), "{flag} {bad}");
        let e = stderr(&o);
        assert!(e.contains(message), "{flag} {bad}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "one-line error: {e}");
    }
}

#[test]
fn eval_refuses_a_ratio_outside_zero_to_one() {
    assert_eval_refuses("--ratio", &["0", "1.5", "NaN"], "--ratio must be in (0, 1]");
}

#[test]
fn eval_refuses_pyramid_scales_outside_zero_to_one() {
    assert_eval_refuses(
        "--pyramid",
        &["0", "1,1.5", "1,NaN", "1,-0.5"],
        "--pyramid scales must be in (0, 1]",
    );
}

#[test]
fn eval_refuses_a_non_positive_ransac_threshold() {
    assert_eval_refuses(
        "--ransac-threshold",
        &["0", "inf", "NaN"],
        "--ransac-threshold must be a positive number of pixels",
    );
}
