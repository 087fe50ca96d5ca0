use clap::Parser;

fn main() {
    let cli = aerotouch_sim::cli::Cli::parse();
    aerotouch_link::logging::init(aerotouch_link::logging::LogFormat::json(cli.log_json));
    match aerotouch_sim::cli::main_with(cli) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
