//! The display hot path — mapping, watchdog, frame building, binary and serial encoding, and
//! deframing — must not allocate: display-output runs it every 1 ms. A counting global allocator
//! is only possible in its own test binary, hence this file.

use haptics_runtime::contract::ForceCommand;
use haptics_runtime::display::mapping::{Curve, Layout, Mapping, MappingParams, Modulation};
use haptics_runtime::display::watchdog::Watchdog;
use haptics_runtime::display::wire::{self, DisplayFrame, FRAME_BYTES, SERIAL_FRAME_BYTES, SerialDeframer};
use std::alloc::{GlobalAlloc, Layout as AllocLayout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    // Only the test's own thread is counted: the harness's threads allocate when they like.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn count() {
    if COUNTING.with(Cell::get) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: AllocLayout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: AllocLayout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: AllocLayout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn display_hot_path_does_not_allocate() {
    let params = MappingParams {
        curve: Curve::Power,
        layout: Layout::Tactors,
        tactor_count: Some(16),
        modulation: Modulation::Both,
        min_level: 0.1,
        ..Default::default()
    };
    let mapping = Mapping::new(&params, "output[0].mapping").expect("valid");
    let mut watchdog = Watchdog::default();
    let mut deframer = SerialDeframer::new();
    let mut checksum = 0.0f64;

    COUNTING.with(|c| c.set(true));
    // The counter works: this allocation is seen.
    let probe = ALLOCATIONS.load(Ordering::Relaxed);
    drop(std::hint::black_box(vec![0u8; 16]));
    assert!(ALLOCATIONS.load(Ordering::Relaxed) > probe);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for i in 0..5000u64 {
        let now_ns = i * 1_000_000;
        let phase = i as f64 * 0.01;
        let force_n = if i % 997 == 0 { [f64::NAN, 0.0, 0.0] } else { [3.0 * phase.cos(), 3.0 * phase.sin(), 1.0] };
        // Every 500 ticks upstream goes silent for 10 ms.
        if i % 500 >= 10 {
            watchdog.on_arrival(now_ns, i, now_ns);
        }
        let zero = watchdog.must_zero(now_ns);
        let command = ForceCommand { tick_seq: i, published_ns: now_ns, force_n, ..Default::default() };
        let mut frame = DisplayFrame::from_command(&command, &mapping.map(force_n), watchdog.fault_bits(), now_ns);
        if zero {
            frame.zero_outputs();
        }
        let mut datagram = [0u8; FRAME_BYTES];
        let n = wire::encode(&frame, &mut datagram);
        let decoded = wire::decode(&datagram[..n]).expect("own frame decodes");
        let mut serial = [0u8; SERIAL_FRAME_BYTES];
        let m = wire::encode_serial(&decoded, &mut serial);
        for &b in &serial[..m] {
            if let Some(Ok(f)) = deframer.push(b) {
                checksum += f64::from(f.amplitude[0]);
            }
        }
    }
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - before;
    COUNTING.with(|c| c.set(false));
    assert_eq!(allocations, 0, "the display hot path allocated {allocations} times");
    assert_eq!(deframer.frames_ok, 5000);
    assert!(checksum > 0.0);
    assert!(watchdog.counts().trips >= 9, "{:?}", watchdog.counts());
}
