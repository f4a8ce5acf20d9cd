//! Security on real processes: everything the selector and its clients create under `/dev/shm`
//! and `/tmp/iceoryx2` is owner-only (with the one exception iceoryx2 hard-codes, tested and
//! documented), another user can neither open it nor connect, a state directory of another
//! user is refused, and instance names and configuration paths cannot escape.
//!
//! Tests that need a second user run the test binary again as `nobody` (`setpriv`), inside a
//! private mount namespace; they are skipped with a note where that is not permitted.

mod support;

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use amf_bridge::client::{Client, ClientError, ClientOptions};
use amf_bridge::transport::{ClientPorts, Ipc};
use amf_bridge::view::Objective;
use iceoryx2::prelude::*;
use serde_json::json;
use support::*;

const NOBODY: u32 = 65534;

#[test]
fn child_role_entry_point() {
    run_role_if_requested(&[("intruder", role_intruder)]);
}

/// As another user: try to read, write and remove every path of `AMF_PATHS`, to list the
/// state directories, and to connect (through the client, and around its checks).
fn role_intruder() {
    let uid = nix::unistd::geteuid().as_raw();
    println!("{TAG}uid {uid}");
    for path in std::env::var("AMF_PATHS").unwrap().lines() {
        let read = std::fs::File::open(path).map(|_| ()).map_err(|e| e.kind());
        let write = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map(|_| ())
            .map_err(|e| e.kind());
        println!("{TAG}open {path} read={read:?} write={write:?}");
    }
    for dir in [IOX_ROOT, SHM] {
        let listed = std::fs::read_dir(dir)
            .map(|d| d.count())
            .map_err(|e| e.kind());
        println!("{TAG}list {dir} {listed:?}");
    }
    if let Some(victim) = std::env::var("AMF_PATHS")
        .unwrap()
        .lines()
        .find(|p| p.starts_with(SHM) && p.ends_with(".data"))
    {
        let removed = std::fs::remove_file(victim).map_err(|e| e.kind());
        println!("{TAG}remove {victim} {removed:?}");
    }
    let instance = std::env::var("AMF_INSTANCE").unwrap();
    let options = ClientOptions {
        connect_timeout: Duration::from_millis(500),
        ..options()
    };
    match Client::connect(&instance, options) {
        Ok(_) => println!("{TAG}client connected"),
        Err(e) => println!("{TAG}client refused: {e}"),
    }
    // Around the client's own checks: straight to iceoryx2.
    let direct = NodeBuilder::new()
        .create::<Ipc>()
        .map_err(|e| format!("{e:?}"))
        .and_then(|node| {
            ClientPorts::open(&node, &instance, 1024)
                .map(|_| ())
                .map_err(|e| e.to_string())
        });
    println!("{TAG}direct {direct:?}");
}

fn entries() -> Vec<(PathBuf, std::fs::Metadata)> {
    let mut all = vec![PathBuf::from(IOX_ROOT)];
    all.extend(walk(Path::new(IOX_ROOT)));
    all.extend(walk(Path::new(SHM)));
    all.into_iter()
        .filter_map(|p| std::fs::symlink_metadata(&p).ok().map(|m| (p, m)))
        .collect()
}

#[test]
fn state_files_are_owner_only_and_another_user_cannot_open_them() {
    isolated(
        "state_files_are_owner_only_and_another_user_cannot_open_them",
        Isolation::default(),
        scenario_owner_only,
    );
}

fn scenario_owner_only() {
    let me = nix::unistd::geteuid().as_raw();
    let selector = Selector::start(&unique("modes"), None, &[]);
    let mut client = Client::connect(&selector.instance, options()).unwrap();
    client.rank(&request(1, 50, 8, Objective::Amf)).unwrap();
    let root_mode = std::fs::metadata(IOX_ROOT).unwrap().permissions().mode() & 0o7777;
    assert_eq!(
        root_mode, 0o700,
        "{IOX_ROOT} is {root_mode:04o}, expected 0700"
    );
    assert!(
        selector
            .proc
            .stderr()
            .contains("restricted iceoryx2 state directory to owner-only"),
        "the private mount started at 0750; the selector must have restricted it"
    );
    let mut files = Vec::new();
    let mut exposed = Vec::new();
    let mut inner_dirs = 0;
    for (path, meta) in entries() {
        let mode = meta.mode() & 0o7777;
        assert_eq!(
            meta.uid(),
            me,
            "{} belongs to uid {}",
            path.display(),
            meta.uid()
        );
        let name = path.to_string_lossy().into_owned();
        if meta.is_dir() {
            let top = [
                IOX_ROOT.to_string(),
                format!("{IOX_ROOT}/nodes"),
                format!("{IOX_ROOT}/services"),
            ];
            if top.contains(&name) {
                assert_eq!(mode, 0o700, "{name} is {mode:04o}");
            } else {
                // Per-node directories iceoryx2 creates 0750, below the 0700 root.
                assert_eq!(mode & 0o027, 0, "{name} is {mode:04o}");
                inner_dirs += 1;
            }
            continue;
        }
        if name.ends_with(".global_mgmt") {
            // iceoryx2 hard-codes world read-write for its global node counter (16 bytes).
            assert_eq!(mode, 0o666, "{name} is {mode:04o}");
            exposed.push(name.clone());
        } else {
            assert_eq!(
                mode & 0o077,
                0,
                "{name} is {mode:04o}: readable or writable by others"
            );
        }
        files.push(name);
    }
    assert!(files
        .iter()
        .any(|f| f.starts_with(SHM) && f.ends_with(".data")));

    // Another user: nothing opens (but the node counter), no listing of the state directory,
    // no removal (sticky /dev/shm), no connection.
    let mut intruder = None;
    if Command::new("setpriv").arg("--help").output().is_ok() {
        let mut command = Command::new("setpriv");
        command
            .args([
                &format!("--reuid={NOBODY}"),
                &format!("--regid={NOBODY}"),
                "--clear-groups",
            ])
            .arg(std::env::current_exe().unwrap())
            .args([
                "child_role_entry_point",
                "--exact",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("AMF_TEST_ROLE", "intruder")
            .env("AMF_PATHS", files.join("\n"))
            .env("AMF_INSTANCE", &selector.instance)
            .env("HOME", "/nonexistent");
        let mut child = Proc::spawn(command, selector.dir.join("intruder.log"));
        let status = child
            .wait_exit(Duration::from_secs(60))
            .expect("intruder hung");
        let lines: Vec<String> = child.lines.try_iter().collect();
        let text = lines.join("\n");
        assert!(
            status.success(),
            "intruder failed: {text}\n{}",
            child.stderr()
        );
        assert!(text.contains(&format!("{TAG}uid {NOBODY}")), "{text}");
        let mut denied = 0;
        for line in lines
            .iter()
            .filter_map(|l| l.split(&format!("{TAG}open ")).nth(1))
        {
            if line.contains(".global_mgmt") {
                assert!(line.contains("read=Ok(()) write=Ok(())"), "{line}");
            } else {
                assert!(
                    line.contains("read=Err(PermissionDenied) write=Err(PermissionDenied)"),
                    "another user could open: {line}"
                );
                denied += 1;
            }
        }
        assert!(
            text.contains(&format!("list {IOX_ROOT} Err(PermissionDenied)")),
            "{text}"
        );
        assert!(text.contains(&format!("list {SHM} Ok(")), "{text}");
        assert!(
            text.contains("Err(PermissionDenied)") && text.contains("remove "),
            "{text}"
        );
        assert!(
            text.contains("client refused:") && text.contains("belongs to uid 0"),
            "{text}"
        );
        assert!(text.contains("direct Err("), "{text}");
        println!("FIGURE security: {} state entries, {denied} files denied to uid {NOBODY}; exposed: {exposed:?} (world rw), /dev/shm file names listable", files.len());
        intruder = Some(
            json!({"uid": NOBODY, "files_denied": denied, "state_dir_listing": "denied", "shm_listing": "allowed (names only)", "unlink_in_dev_shm": "denied (sticky)", "client_connect": "refused", "direct_iceoryx2_open": "failed"}),
        );
    } else {
        println!("NOTE: setpriv is missing; the other-user half of this test was skipped");
    }
    record_figures(
        "security",
        json!({"state_entries": files.len(), "inner_node_dirs_0750_under_0700_root": inner_dirs, "root_mode": "0700",
               "world_accessible": exposed, "other_user": intruder}),
    );
}

#[test]
fn a_state_directory_of_another_user_is_refused() {
    isolated(
        "a_state_directory_of_another_user_is_refused",
        Isolation {
            iox_options: "mode=0777,uid=65534,gid=65534",
            ..Isolation::default()
        },
        scenario_foreign_root,
    );
}

fn scenario_foreign_root() {
    let mut selector = Selector::spawn(&unique("foreign"), None, &[]);
    let status = selector
        .proc
        .wait_exit(Duration::from_secs(20))
        .expect("selector started");
    assert!(!status.success());
    let stderr = selector.proc.stderr();
    assert!(
        stderr.contains(&format!(
            "{IOX_ROOT} belongs to uid {NOBODY}, not to this user"
        )),
        "{stderr}"
    );
    assert!(
        walk(Path::new(IOX_ROOT)).is_empty(),
        "the selector wrote into a foreign directory"
    );
    match Client::connect(&selector.instance, options()) {
        Err(e @ ClientError::StateDir(_)) => assert!(e.to_string().contains("belongs to uid")),
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a client used a foreign state directory"),
    }
}

fn serve(args: &[&str]) -> (bool, String, Duration) {
    let started = Instant::now();
    let mut child = Command::new(selector_bin())
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("amf-selector {args:?} did not exit within 10 s");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
        started.elapsed(),
    )
}

#[test]
fn bad_instance_names_are_refused_by_the_cli_and_the_client() {
    let long = "x".repeat(65);
    for bad in [
        "", "../etc", "a/b", "/abs", "a b", "é", "x.y", "a\\b", &long,
    ] {
        let (ok, stderr, _) = serve(&["serve", "--instance", bad]);
        assert!(!ok, "--instance {bad:?} accepted");
        assert!(stderr.contains("instance name"), "{bad:?}: {stderr}");
        let dir = scratch_dir("names");
        let config = dir.join("c.toml");
        std::fs::write(&config, format!("[service]\ninstance = {bad:?}\n")).unwrap();
        let (ok, stderr, _) = serve(&["serve", "--config", config.to_str().unwrap()]);
        assert!(
            !ok && stderr.contains("service.instance"),
            "{bad:?}: {stderr}"
        );
        match Client::connect(bad, options()) {
            Err(ClientError::Open(e)) => assert!(e.to_string().contains("instance name"), "{e}"),
            Err(e) => panic!("{bad:?}: unexpected error {e}"),
            Ok(_) => panic!("{bad:?}: connected"),
        }
    }
    // Nothing was created for any of them.
    assert!(!Path::new(IOX_ROOT)
        .join("..")
        .join("etc")
        .join("rank")
        .exists());
}

#[test]
fn configuration_paths_cannot_hang_escape_or_mislead() {
    let dir = scratch_dir("configs");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.display().to_string()
    };
    let big = dir.join("big.toml");
    std::fs::write(&big, vec![b'#'; 2 << 20]).unwrap();
    let file = write("plain-file", "x");
    // A FIFO would block a reader forever.
    let fifo = dir.join("fifo.toml");
    nix::unistd::mkfifo(&fifo, nix::sys::stat::Mode::S_IRWXU).unwrap();
    let cases: Vec<(String, &str)> = vec![
        ("/dev/zero".into(), "not a regular file"),
        (fifo.display().to_string(), "not a regular file"),
        (dir.display().to_string(), "not a regular file"),
        ("/nonexistent/amf.toml".into(), "cannot read config file"),
        (big.display().to_string(), "at most 1048576 bytes"),
        (
            write("rel.toml", "[service]\nshm_dir = \"dev/shm\"\n"),
            "absolute path",
        ),
        (
            write("dots.toml", "[service]\nshm_dir = \"/dev/shm/../../etc\"\n"),
            "`..`",
        ),
        (
            write("file.toml", &format!("[service]\nshm_dir = {file:?}\n")),
            "is not a directory",
        ),
        (
            write("none.toml", "[service]\nshm_dir = \"/nonexistent\"\n"),
            "is not a directory",
        ),
        (
            write(
                "interval.toml",
                "[service]\ncleanup_interval_ms = 86400000\n",
            ),
            "limit is 60000",
        ),
        (
            write("unknown.toml", "[service]\nshm_dri = \"/dev/shm\"\n"),
            "unknown field",
        ),
    ];
    let mut times = Vec::new();
    for (path, needle) in &cases {
        let (ok, stderr, took) = serve(&["serve", "--instance", &unique("cfg"), "--config", path]);
        assert!(!ok, "--config {path} accepted");
        assert!(
            stderr.contains(needle),
            "--config {path}: expected {needle:?} in {stderr}"
        );
        times.push(took);
    }
    // The offline mode reads its configuration the same way.
    let (ok, stderr, _) = serve(&[
        "rank",
        "--input",
        "/nonexistent.npz",
        "--output",
        "-",
        "--config",
        "/dev/zero",
    ]);
    assert!(!ok && stderr.contains("not a regular file"), "{stderr}");
    let slowest = times.iter().max().unwrap();
    println!(
        "FIGURE config refusals: {} cases, slowest refusal {slowest:?}",
        cases.len()
    );
}
