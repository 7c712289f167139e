//! The device-builder examples in `examples/display/` against the Rust encoder: the C header
//! (compiled with gcc), the standard-library Python UDP receiver, and the iceoryx2 Python
//! subscriber. A missing tool skips its test with a loud message rather than failing, because
//! these check the examples, not the runtime.

#![allow(clippy::unwrap_used, clippy::expect_used, reason = "an integration test: a failed unwrap is a failed test")]

use haptics_runtime::contract::{ContactCode, ForceCommand, fault_flags};
use haptics_runtime::display::display_faults;
use haptics_runtime::display::mapping::{Layout, Mapping, MappingParams, Modulation};
use haptics_runtime::display::wire::{self, DisplayFrame, FRAME_BYTES};
use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn examples_dir() -> PathBuf {
    repo_root().join("examples/display")
}

fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("haptics-display-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn tool_available(program: &str, arg: &str) -> bool {
    Command::new(program).arg(arg).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

/// Written straight to stderr, not through `eprintln!`, so the test harness does not capture it
/// and the skip is visible in a normal `cargo test` run.
fn skip(test: &str, why: &str) {
    let _ = writeln!(std::io::stderr(), "\n!!!!!!!! SKIPPED {test}: {why} !!!!!!!!\n");
}

/// A frame as display-output would build it: a command through a 4-tactor ring mapping.
/// Reads an example's stdout to its end (after `first`, its first line, already read), waits
/// for it and takes its stderr: (status, stdout, stderr).
fn finish_child(
    child: &mut std::process::Child,
    reader: impl BufRead,
    first: String,
) -> (std::process::ExitStatus, String, String) {
    let mut output = first;
    for line in reader.lines() {
        output.push_str(&line.expect("line"));
        output.push('\n');
    }
    let status = child.wait().expect("the example exits");
    let mut stderr = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut stderr);
    }
    (status, output, stderr)
}

/// Builds a C program against the example header, strictly (C11, all warnings are errors).
fn compile_c(src: &Path, exe: &Path) -> PathBuf {
    let out = Command::new("gcc")
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O1", "-I"])
        .arg(examples_dir())
        .arg(src)
        .arg("-o")
        .arg(exe)
        .output()
        .expect("run gcc");
    assert!(out.status.success(), "gcc failed:\n{}", String::from_utf8_lossy(&out.stderr));
    exe.to_owned()
}

fn frame(seq: u64, force_n: [f64; 3], faults: u32) -> DisplayFrame {
    let params = MappingParams {
        deadband_n: 0.0,
        saturation_n: 4.0,
        layout: Layout::Tactors,
        tactor_count: Some(4),
        modulation: Modulation::Both,
        ..Default::default()
    };
    let mapping = Mapping::new(&params, "output[0].mapping").expect("valid mapping");
    let command = ForceCommand {
        tick_seq: seq,
        // Wrapping: the tests also send seq near u64::MAX.
        deadline_ns: seq.wrapping_mul(1_000_000),
        published_ns: seq.wrapping_mul(1_000_000).wrapping_add(40_000),
        force_n,
        contact: ContactCode::InContact as u32,
        method: 3,
        faults,
        ..Default::default()
    };
    DisplayFrame::from_command(&command, &mapping.map(force_n), 0, seq.wrapping_mul(1_000_000).wrapping_add(90_000))
}

const C_PROGRAM: &str = r#"
#include <stdio.h>
#include <stdlib.h>
#include "haptics_display.h"

static unsigned bits(float f) { uint32_t u; memcpy(&u, &f, sizeof u); return (unsigned)u; }

int main(int argc, char **argv) {
    printf("crc_check=%08x\n", (unsigned)hxfc_crc32((const uint8_t *)"123456789", 9));
    for (int i = 1; i < argc; i++) {
        uint8_t buf[512];
        FILE *f = fopen(argv[i], "rb");
        if (!f) { printf("error=open\n"); return 1; }
        size_t n = fread(buf, 1, sizeof buf, f);
        fclose(f);
        hxfc_frame fr;
        hxfc_status s = hxfc_decode(buf, n, &fr);
        if (s != HXFC_OK) { printf("error=%s\n", hxfc_status_name(s)); continue; }
        printf("seq=%llu deadline_ns=%llu published_ns=%llu sent_ns=%llu force_n=%08x,%08x,%08x norm=%08x "
               "contact=%u faults=%08x method=%u flags=%u zero=%d channels=",
               (unsigned long long)fr.seq, (unsigned long long)fr.deadline_ns,
               (unsigned long long)fr.published_ns, (unsigned long long)fr.sent_ns,
               bits(fr.force_n[0]), bits(fr.force_n[1]), bits(fr.force_n[2]), bits(fr.force_norm_n),
               (unsigned)fr.contact, (unsigned)fr.faults, (unsigned)fr.method, (unsigned)fr.flags,
               hxfc_demands_zero(&fr));
        for (unsigned c = 0; c < fr.channel_count; c++) printf("%s%08x@%08x", c ? "," : "", bits(fr.amplitude[c]), bits(fr.frequency_hz[c]));
        printf("\n");
    }
    hxfc_watchdog w = {3000000u, 0, 0, 0, 0};
    hxfc_frame a = {0};
    a.seq = 5;
    int first = hxfc_watchdog_arrival(&w, &a, 1000000u);
    int dup = hxfc_watchdog_arrival(&w, &a, 2000000u);
    printf("watchdog first=%d dup=%d live=%d zero_after=%d\n", first, dup,
           !hxfc_watchdog_must_zero(&w, 4000000u), hxfc_watchdog_must_zero(&w, 4000001u));
    return 0;
}
"#;

/// The line the C program prints for `f`: floats as their IEEE-754 bits, so equal text means
/// equal values, bit for bit.
fn c_line(f: &DisplayFrame) -> String {
    let b = |x: f32| format!("{:08x}", x.to_bits());
    let channels: Vec<String> =
        f.amplitudes().iter().zip(f.frequencies_hz()).map(|(a, hz)| format!("{}@{}", b(*a), b(*hz))).collect();
    format!(
        "seq={} deadline_ns={} published_ns={} sent_ns={} force_n={},{},{} norm={} contact={} faults={:08x} method={} \
         flags={} zero={} channels={}",
        f.seq,
        f.deadline_ns,
        f.published_ns,
        f.sent_ns,
        b(f.force_n[0]),
        b(f.force_n[1]),
        b(f.force_n[2]),
        b(f.force_norm_n),
        f.contact,
        f.faults,
        f.method,
        f.flags,
        i32::from(f.demands_zero()),
        channels.join(",")
    )
}

#[test]
fn display_example_c_header_decodes_rust_frames() {
    if !tool_available("gcc", "--version") {
        skip("display_example_c_header_decodes_rust_frames", "gcc is not on PATH");
        return;
    }
    let dir = scratch_dir("c");
    let src = dir.join("decode.c");
    std::fs::write(&src, C_PROGRAM).expect("write C source");
    let exe = compile_c(&src, &dir.join("decode"));

    let frames = [
        frame(1, [1.5, -0.25, 0.75], fault_flags::CLAMPED),
        frame(u64::MAX - 1, [-3.0, 2.0, 1e-7], 0),
        frame(3, [0.0; 3], fault_flags::SHUTTING_DOWN),
    ];
    let mut paths = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let mut buf = [0u8; FRAME_BYTES];
        wire::encode(f, &mut buf);
        let p = dir.join(format!("frame{i}.bin"));
        std::fs::write(&p, buf).expect("write frame");
        paths.push(p);
        if i == 0 {
            // The same frame with one bit flipped: the C decoder must reject its CRC.
            buf[20] ^= 0x10;
            let p = dir.join("corrupt.bin");
            std::fs::write(&p, buf).expect("write frame");
            paths.push(p);
        }
    }
    let out = Command::new(&exe).args(&paths).output().expect("run the C decoder");
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = stdout.lines().collect();
    let expected = [
        "crc_check=cbf43926".to_owned(),
        c_line(&frames[0]),
        "error=crc32".to_owned(),
        c_line(&frames[1]),
        c_line(&frames[2]),
        "watchdog first=1 dup=0 live=1 zero_after=1".to_owned(),
    ];
    assert_eq!(lines, expected, "C decoder output:\n{stdout}");
    assert!(frames[2].demands_zero() && lines[4].contains("zero=1"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Runs `udp_receiver.py`, sends it datagrams from the Rust encoder, and checks what it printed.
#[test]
fn display_example_udp_receiver_py() {
    if !tool_available("python3", "--version") {
        skip("display_example_udp_receiver_py", "python3 is not on PATH");
        return;
    }
    let script = examples_dir().join("udp_receiver.py");
    // 3 frames, a duplicate, a corrupted one, silence, then 2 more and one with WATCHDOG_ZEROED.
    let count = 8;
    let mut child = Command::new("python3")
        .arg(&script)
        .args(["--bind", "127.0.0.1", "--port", "0", "--watchdog-ms", "3", "--count", &count.to_string()])
        .args(["--timeout", "20"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start python3");
    let stdout = child.stdout.take().expect("stdout");
    let mut reader = BufReader::new(stdout);
    let mut first = String::new();
    reader.read_line(&mut first).expect("read the listening line");
    let port: u16 = first
        .trim()
        .strip_prefix("listening 127.0.0.1:")
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("unexpected first line {first:?}"));

    let sock = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let send = |f: &DisplayFrame| {
        let mut buf = [0u8; FRAME_BYTES];
        let n = wire::encode(f, &mut buf);
        sock.send_to(&buf[..n], ("127.0.0.1", port)).expect("send");
    };
    let frames: Vec<DisplayFrame> = (10..13).map(|s| frame(s, [2.0, 0.0, 0.5], 0)).collect();
    for f in &frames {
        send(f);
    }
    send(&frames[2]);
    let mut corrupt = [0u8; FRAME_BYTES];
    wire::encode(&frames[0], &mut corrupt);
    corrupt[100] ^= 1;
    sock.send_to(&corrupt, ("127.0.0.1", port)).expect("send");
    // Far beyond the 3 ms watchdog, even on a loaded machine.
    std::thread::sleep(Duration::from_millis(150));
    send(&frame(13, [0.0, 2.0, 0.0], 0));
    send(&frame(14, [0.0, 2.0, 0.0], 0));
    let mut zeroed = frame(15, [0.0; 3], 0);
    zeroed.faults |= display_faults::WATCHDOG_ZEROED;
    send(&zeroed);

    let (status, output, stderr) = finish_child(&mut child, reader, first.clone());
    assert!(status.success(), "receiver failed ({status}):\n{output}\n{stderr}");

    let lines: Vec<&str> = output.lines().collect();
    let find = |pred: &dyn Fn(&str) -> bool| lines.iter().position(|l| pred(l));
    let f10 = find(&|l| l.starts_with("frame seq=10 new=1 ")).expect("frame 10");
    let line10 = lines[f10];
    // Tactor 0 (+x) sees 2 N of a 4 N saturation: 0.5 at 80 + 0.5·170 Hz; the others ≤ 0.
    assert!(line10.contains("force_n=2,0,0.5 "), "{line10}");
    assert!(line10.contains("contact=1 faults=0x0 method=3 channels=0.5,0,0,0 freq_hz=165,80,80,80"), "{line10}");
    let f12 = find(&|l| l.starts_with("frame seq=12 new=1 ")).expect("frame 12");
    let dup = find(&|l| l.starts_with("frame seq=12 new=0 ")).expect("duplicate of 12 is not new");
    let reject = find(&|l| l == "reject reason=crc32 bytes=204").expect("corrupted datagram rejected");
    let f13 = find(&|l| l.starts_with("frame seq=13 new=1 ")).expect("frame 13");
    let silence = lines[dup..f13].iter().position(|l| l.starts_with("zero reason=watchdog")).map(|i| i + dup);
    assert!(silence.is_some(), "the receiver zeroed during the 150 ms silence:\n{output}");
    assert!(f10 < f12 && f12 < dup && dup < reject && reject < f13, "{output}");
    assert!(lines[f13 + 1..].iter().any(|l| l.starts_with("live seq=13")), "{output}");
    assert!(lines.iter().any(|l| l.starts_with("zero reason=faults faults=0x10000")), "{output}");
    assert!(
        lines.last().is_some_and(|l| l.starts_with(&format!("done datagrams={count} frames=7 rejected=1"))),
        "{output}"
    );
}

/// Publishes `ForceCommand`s over iceoryx2 in a private instance and checks that
/// `force_subscriber.py` (the official Python bindings + the ctypes mirror) reads them. Needs a
/// Python with `iceoryx2==0.10.*`: `HAPTICS_IOX2_PYTHON` names it (default `python3`).
#[test]
fn display_example_force_subscriber_py() {
    let python = std::env::var("HAPTICS_IOX2_PYTHON").unwrap_or_else(|_| "python3".to_owned());
    let has_bindings = Command::new(&python)
        .args(["-c", "import iceoryx2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !has_bindings {
        skip(
            "display_example_force_subscriber_py",
            &format!("`{python}` has no iceoryx2 module (pip install 'iceoryx2==0.10.*', or set HAPTICS_IOX2_PYTHON)"),
        );
        return;
    }
    use haptics_runtime::transport::{Endpoint, remove_stale_resources};
    let instance = format!("disp-py-{}", std::process::id());
    let endpoint = Endpoint::open(&instance, "display-test").expect("node");
    let publisher = endpoint.publisher::<ForceCommand>().expect("publisher");

    let count = 5;
    let mut child = Command::new(&python)
        .arg(examples_dir().join("force_subscriber.py"))
        .args(["--instance", &instance, "--count", &count.to_string(), "--timeout", "20"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the subscriber");
    let mut reader = BufReader::new(child.stdout.take().expect("stdout"));
    let mut first = String::new();
    reader.read_line(&mut first).expect("subscribed line");
    assert_eq!(first.trim(), format!("subscribed haptics/force/command prefix=hx_{instance}_"));
    for seq in 100..100 + count {
        let command = ForceCommand {
            tick_seq: seq,
            force_n: [0.25 * seq as f64, -1.0, 0.5],
            contact: ContactCode::InContact as u32,
            method: 2,
            faults: if seq == 104 { fault_flags::SHUTTING_DOWN } else { 0 },
            demo_id: 7,
            ..Default::default()
        };
        publisher.send(command).expect("send");
        std::thread::sleep(Duration::from_millis(2));
    }
    let (status, output, stderr) = finish_child(&mut child, reader, first);
    drop(publisher);
    drop(endpoint);
    let _ = remove_stale_resources(&instance);
    // iceoryx2 keeps a 16-byte per-prefix management segment after its last node is gone; this
    // instance is private to the test, so remove it rather than litter /dev/shm.
    let prefix = format!("hx_{instance}_");
    if let Ok(entries) = std::fs::read_dir("/dev/shm") {
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    assert!(status.success(), "subscriber failed ({status}):\n{output}\n{stderr}");
    assert!(output.contains("command seq=100 new=1 force_n=25,-1,0.5 contact=1 faults=0x0 method=2"), "{output}");
    assert!(output.contains("command seq=104 new=1 force_n=26,-1,0.5 contact=1 faults=0x80 method=2"), "{output}");
    assert!(output.trim_end().ends_with(&format!("done commands={count}")), "{output}");
}

#[test]
fn display_example_frame_writer_is_deterministic() {
    // The examples' expectations assume encode() is a pure function of the frame.
    let f = frame(42, [1.0, 2.0, 3.0], 0);
    let (mut a, mut b) = ([0u8; FRAME_BYTES], [0xAAu8; FRAME_BYTES]);
    wire::encode(&f, &mut a);
    wire::encode(&f, &mut b);
    assert_eq!(a, b);
    let mut sink = Vec::new();
    sink.write_all(&a).expect("write");
    assert_eq!(wire::decode(&sink), Ok(f));
}

/// The C header's constants and its `haptics_force_command` mirror agree with the Rust contract:
/// every fault bit by name, and every field's offset (printed by a C program built with gcc).
#[test]
fn display_example_c_header_mirrors_the_contract() {
    let header = std::fs::read_to_string(examples_dir().join("haptics_display.h")).expect("read header");
    let bits = [
        ("VISION_STALE", fault_flags::VISION_STALE),
        ("KINEMATICS_STALE", fault_flags::KINEMATICS_STALE),
        ("NON_FINITE_INPUT", fault_flags::NON_FINITE_INPUT),
        ("NO_VISION_YET", fault_flags::NO_VISION_YET),
        ("NO_KINEMATICS_YET", fault_flags::NO_KINEMATICS_YET),
        ("CLAMPED", fault_flags::CLAMPED),
        ("RATE_LIMITED", fault_flags::RATE_LIMITED),
        ("SHUTTING_DOWN", fault_flags::SHUTTING_DOWN),
        ("KINEMATICS_DEAD", fault_flags::KINEMATICS_DEAD),
        ("CAMERA_DEAD", fault_flags::CAMERA_DEAD),
        ("VISION_DEAD", fault_flags::VISION_DEAD),
        ("KINEMATICS_BRIDGED", fault_flags::KINEMATICS_BRIDGED),
        ("STIFFNESS_FALLBACK", fault_flags::STIFFNESS_FALLBACK),
        ("CONTACT_HELD", fault_flags::CONTACT_HELD),
        ("EFFORT_MISSING", fault_flags::EFFORT_MISSING),
        ("WATCHDOG_ZEROED", display_faults::WATCHDOG_ZEROED),
        ("SATURATED", display_faults::SATURATED),
        ("NON_FINITE_FORCE", display_faults::NON_FINITE_FORCE),
    ];
    for (name, value) in bits {
        let define = format!("#define HXFC_FAULT_{name} (1u << {})", value.trailing_zeros());
        assert!(header.contains(&define), "haptics_display.h lacks `{define}`");
    }
    let defined = header.lines().filter(|l| l.starts_with("#define HXFC_FAULT_")).count();
    assert_eq!(defined, bits.len(), "the header defines fault bits the contract does not have");

    if !tool_available("gcc", "--version") {
        skip("display_example_c_header_mirrors_the_contract (offsets)", "gcc is not on PATH");
        return;
    }
    let dir = scratch_dir("c-offsets");
    let src = dir.join("offsets.c");
    let fields = [
        "tick_seq",
        "deadline_ns",
        "published_ns",
        "force_n",
        "raw_force_n",
        "stiffness_n_per_m",
        "contact",
        "method",
        "frame_capture_ns",
        "frame_seq",
        "kinematics_sample_ns",
        "kinematics_seq",
        "faults",
        "demo_id",
        "vision_contact",
        "reserved",
        "method_force_n",
    ];
    let mut c = String::from("#include <stdio.h>\n#include \"haptics_display.h\"\nint main(void) {\n");
    c.push_str("    printf(\"size %zu\\n\", sizeof(haptics_force_command));\n");
    for f in fields {
        c.push_str(&format!("    printf(\"{f} %zu\\n\", offsetof(haptics_force_command, {f}));\n"));
    }
    c.push_str("    return 0;\n}\n");
    std::fs::write(&src, c).expect("write C source");
    let exe = compile_c(&src, &dir.join("offsets"));
    let out = Command::new(&exe).output().expect("run the offsets program");
    let printed = String::from_utf8_lossy(&out.stdout).into_owned();
    let rust = [
        ("size", std::mem::size_of::<ForceCommand>()),
        ("tick_seq", std::mem::offset_of!(ForceCommand, tick_seq)),
        ("deadline_ns", std::mem::offset_of!(ForceCommand, deadline_ns)),
        ("published_ns", std::mem::offset_of!(ForceCommand, published_ns)),
        ("force_n", std::mem::offset_of!(ForceCommand, force_n)),
        ("raw_force_n", std::mem::offset_of!(ForceCommand, raw_force_n)),
        ("stiffness_n_per_m", std::mem::offset_of!(ForceCommand, stiffness_n_per_m)),
        ("contact", std::mem::offset_of!(ForceCommand, contact)),
        ("method", std::mem::offset_of!(ForceCommand, method)),
        ("frame_capture_ns", std::mem::offset_of!(ForceCommand, frame_capture_ns)),
        ("frame_seq", std::mem::offset_of!(ForceCommand, frame_seq)),
        ("kinematics_sample_ns", std::mem::offset_of!(ForceCommand, kinematics_sample_ns)),
        ("kinematics_seq", std::mem::offset_of!(ForceCommand, kinematics_seq)),
        ("faults", std::mem::offset_of!(ForceCommand, faults)),
        ("demo_id", std::mem::offset_of!(ForceCommand, demo_id)),
        ("vision_contact", std::mem::offset_of!(ForceCommand, vision_contact)),
        ("reserved", std::mem::offset_of!(ForceCommand, reserved)),
        ("method_force_n", std::mem::offset_of!(ForceCommand, method_force_n)),
    ];
    let expected: String = rust.iter().map(|(n, v)| format!("{n} {v}\n")).collect();
    assert_eq!(printed, expected, "C mirror and Rust ForceCommand differ");
    let _ = std::fs::remove_dir_all(&dir);
}
