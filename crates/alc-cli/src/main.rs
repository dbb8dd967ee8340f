//! `alc`: the robot-side command line. Builds requests from the files a
//! robot already has (a g2o or TORO pose graph, a ROS map, optional
//! lighthouse and view score files), asks an alc server (or plans in this
//! process with `--local`), and prints the decision, writes the request
//! for grpcurl, or draws the decision as SVG.

fn main() -> std::process::ExitCode {
    alc_cli::cli::main()
}
