fn main() {
    use clap::Parser;
    let args = haptics_services::view::ViewArgs::parse();
    if let Err(e) = haptics_services::view::run(&args) {
        eprintln!("[{}] error: {e:#}", haptics_services::view::SERVICE);
        std::process::exit(1);
    }
}
