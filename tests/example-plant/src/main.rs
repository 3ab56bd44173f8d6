//! `crane`: evompc's whole command line, with the crane registered as `kind = "crane"`.

fn main() -> std::process::ExitCode {
    evompc::App::new()
        .plant("crane", crane::Crane::from_params)
        .run()
}
