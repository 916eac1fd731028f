//! `--threads`, the one libtorch thread count every command takes.

/// libtorch's intra-op threads for the command's networks.
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct Threads {
    /// libtorch threads for the networks (at least 1). Default 1: the latencies the commands
    /// print and docs/ quote are one core's, several commands run side by side in the tests,
    /// and two threads beside other work on a 2-core machine made a retrieval flight 1.9×
    /// slower (docs/benchmarks.md). Give training and index builds the machine's cores.
    #[arg(long = "threads", default_value_t = 1, value_parser = at_least_one)]
    pub threads: i32,
}

impl Threads {
    /// Sets libtorch's thread count for the rest of the process.
    pub fn apply(self) {
        tch::set_num_threads(self.threads);
    }
}

/// A thread count: an integer of at least 1 (clap names the flag and the value beside it).
fn at_least_one(text: &str) -> Result<i32, String> {
    match text.parse::<i32>() {
        Ok(n) if n >= 1 => Ok(n),
        Ok(_) => Err("must be at least 1".into()),
        Err(e) => Err(format!("not a thread count: {e}")),
    }
}
