// scratch: dump tip positions at 30 Hz for every demo of a scenario file (not committed)
use haptics_runtime::twin::mechanics::{STEP_NS, Simulation};
use haptics_runtime::twin::scenario::Scenario;
fn main() {
    let path = std::env::args().nth(1).unwrap();
    let s = Scenario::from_file(std::path::Path::new(&path)).unwrap();
    println!("demo,split,viewpoint,arm,t_s,x,y,z,contact");
    for d in s.demonstrations() {
        let mut sim = Simulation::new(&s, &[d.id]).unwrap();
        let n = d.duration_ns / STEP_NS;
        for k in 0..n {
            let x = *sim.step();
            if k % 33 == 0 {
                println!(
                    "{},{:?},{},{},{:.3},{:.6},{:.6},{:.6},{}",
                    d.id,
                    d.split,
                    d.viewpoint,
                    d.arm,
                    x.demo_t_ns as f64 * 1e-9,
                    x.tip_pos_m[0],
                    x.tip_pos_m[1],
                    x.tip_pos_m[2],
                    x.in_contact as u8
                );
            }
        }
    }
}
