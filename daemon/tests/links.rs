//! The production daemon links neither the task profiles' crates nor the MIDI stack (issue 26):
//! `awm-water`, `awm-midi` and `midir` are `awm-tasks`' dependencies, not `awm-daemon`'s. Read
//! off `cargo tree` (normal and build dependencies); `awm-onnx` must be in the same listing, so
//! an empty or failed listing cannot pass.

use std::process::Command;

#[test]
fn awmd_links_neither_the_water_scene_nor_midi() {
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .args(["tree", "-p", "awm-daemon", "-e", "normal,build"])
        .args(["--prefix", "none", "--locked", "--offline"])
        .current_dir(awm_tests::root())
        .output()
        .expect("running cargo tree");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "cargo tree failed:\n{}{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    let crates: Vec<&str> = stdout.lines().map(str::trim_start).collect();
    for banned in ["awm-water", "awm-midi", "midir"] {
        let hits: Vec<&&str> = crates.iter().filter(|l| l.starts_with(banned)).collect();
        assert!(hits.is_empty(), "awm-daemon depends on {banned}: {hits:?}");
    }
    assert!(
        crates.iter().any(|l| l.starts_with("awm-onnx ")),
        "awm-onnx missing from the tree of awm-daemon:\n{stdout}"
    );
}
