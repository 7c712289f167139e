fn main() {
    use clap::Parser;
    let args = haptics_services::view::ViewArgs::parse();
    if let Err(e) = haptics_services::view::run(&args) {
        eprintln!("[{}] error: {}", haptics_services::view::SERVICE, haptics_services::common::error_chain(&e));
        std::process::exit(1);
    }
}
