//! A local subscriber of a run's force commands over iceoryx2 shared memory: what a display or
//! console process on the same host writes (README, "Connect a display").
//!
//! ```sh
//! target/release/haptics run &                       # instance `haptics` (config/default.toml)
//! cargo run --release -p haptics-runtime --example force_subscriber -- haptics 2000
//! ```
//!
//! Prints one line per 100 commands, and zeroes (says so) when no new command arrived for 3 ms:
//! the same downstream watchdog rule as display-output (docs/display-protocol.md).

use haptics_runtime::contract::{ForceCommand, fault_flags};
use haptics_runtime::display::watchdog::Watchdog;
use haptics_runtime::{clock, transport::Endpoint};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let instance = args.next().unwrap_or_else(|| "haptics".into());
    let count: u64 = args.next().map(|n| n.parse()).transpose()?.unwrap_or(1000);
    let endpoint = Endpoint::open(&instance, "example-force-subscriber")?;
    let commands = endpoint.subscriber::<ForceCommand>()?;
    let mut watchdog = Watchdog::default();
    let (mut received, mut zeroed) = (0u64, false);
    let give_up_ns = clock::now_ns() + 30_000_000_000;
    while received < count && clock::now_ns() < give_up_ns {
        commands.drain(|c| {
            received += 1;
            watchdog.on_arrival(clock::now_ns(), c.tick_seq, c.published_ns);
            if c.tick_seq % 100 == 0 {
                let stopping = c.faults & fault_flags::SHUTTING_DOWN != 0;
                println!(
                    "seq {:>7} force_n {:+.3?} faults {:#06x}{}",
                    c.tick_seq,
                    c.force_n,
                    c.faults,
                    if stopping { " (stopping)" } else { "" }
                );
            }
        })?;
        let must_zero = watchdog.must_zero(clock::now_ns());
        if must_zero != zeroed {
            println!("{}", if must_zero { "no new command for 3 ms: actuators to zero" } else { "commands resumed" });
            zeroed = must_zero;
        }
        std::thread::sleep(std::time::Duration::from_micros(250));
    }
    println!("received {received} commands");
    Ok(())
}
