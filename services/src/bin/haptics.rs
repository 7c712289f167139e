use clap::Parser;

fn main() {
    let cli = haptics_services::cli::Cli::parse();
    match haptics_services::cli::run(cli) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("[haptics] error: {}", haptics_services::common::error_chain(&e));
            std::process::exit(1);
        }
    }
}
