//! `tanks`: evompc's whole command line, with the two tanks registered as `kind = "tanks"`.

fn main() -> std::process::ExitCode {
    evompc::App::new()
        .plant("tanks", crane::tanks::Tanks::from_params)
        .run()
}
