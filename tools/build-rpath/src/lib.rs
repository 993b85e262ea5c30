//! Cargo does not put the library folders of `-sys` crates on the run-time search path, and
//! `[env] LD_LIBRARY_PATH` is overridden by cargo itself, so every package whose binaries or tests
//! load `.deps/` libraries calls this from its `build.rs`.

/// Adds `-Wl,-rpath,<dir>` for each directory named by the environment variables in `vars`
/// (set by `.cargo/config.toml` or by a `links` dependency such as `DEP_TCH_LIBTORCH_LIB`).
pub fn bake(vars: &[&str]) {
    for var in vars {
        println!("cargo::rerun-if-env-changed={var}");
        match std::env::var(var) {
            Ok(dir) => println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}"),
            Err(_) => println!("cargo::warning={var} is not set: run tools/setup, binaries may not find their libraries"),
        }
    }
}
