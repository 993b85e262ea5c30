//! `ilq`: the trainer's command line. Parses the flags and dispatches to `ilq_trainer::cli`.

use std::process::ExitCode;

use clap::Parser;
use ilq_trainer::cli::args::{Cli, Command, SweepCommand};
use ilq_trainer::cli::commands::*;
use ilq_trainer::data::collect;
use ilq_trainer::{malloc, system};

fn main() -> ExitCode {
    ilq_sim::signals::restore_default_sigpipe();
    ilq_sim::signals::ignore_sigxfsz();
    let malloc_tuned = malloc::tune();
    let cli = Cli::parse();
    if matches!(cli.command, Command::Collect { .. }) {
        collect::pin_cpu_kernels();
    }
    system::set_threads(cli.threads.map(usize::from));
    let result = match cli.command {
        Command::Info { json } => info(json, malloc_tuned),
        Command::Behavior { command } => behavior_cmd(command),
        Command::Collect(args) => collect_cmd(args),
        Command::Dataset { command } => dataset_cmd(command),
        Command::Progress { runs, json } => progress_cmd(&runs, json),
        Command::Metrics { runs, from, to } => metrics_cmd(&runs, from, to),
        Command::ValueCheck { run, trace, json } => value_check_cmd(&run, &trace, json),
        Command::Coverage { tasks, runs, data, models, out } => coverage_cmd(tasks, &runs, &data, &models, &out),
        Command::MazePlot { env, dataset, policy, episodes, out } => maze_plot_cmd(env, dataset.as_deref(), &policy, episodes, &out),
        Command::FallCheck { run, json } => fall_check_cmd(&run, json),
        Command::PrecisionCheck { run, batches, json } => precision_check_cmd(&run, batches, json),
        Command::TargetCheck { run, json } => target_check_cmd(&run, json),
        Command::LimitationCheck { run, states, draws, json } => limitation_check_cmd(&run, states, draws, json),
        Command::Export { checkpoint, policy, out, weights, calibration } => {
            export_cmd(checkpoint.as_deref(), policy.as_deref(), &out, weights, calibration.as_deref())
        }
        Command::Report { runs, paper, out, plots, diagnosis, steps, ablations } => {
            report_cmd(&runs, &paper, &out, &plots, &diagnosis, steps, ablations.as_deref())
        }
        Command::Train(args) => train_cmd(args),
        Command::Publish(args) => publish_cmd(args),
        Command::Sweep { command: Some(SweepCommand::Status { dir, json }), .. } => sweep_status_cmd(&dir, json),
        Command::Sweep { command: None, grid, out } => sweep_cmd(grid, out),
        Command::Bench { updates: true, rounds, calls, json, .. } => updates_cmd(rounds, calls, json),
        Command::Bench { policy, env, rounds, calls, json, .. } => bench_cmd(&policy.expect("clap requires --policy"), env, rounds, calls, json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // A stop on SIGTERM is what was asked for, not a failure.
            if e.downcast_ref::<ilq_trainer::stop::Stopped>().is_some() {
                eprintln!("ilq: {e:#}");
            } else {
                eprintln!("ilq: error: {e:#}");
            }
            if e.downcast_ref::<ilq_trainer::run::run_lock::Busy>().is_some() {
                ExitCode::from(ilq_trainer::run::run_lock::Busy::EXIT_CODE)
            } else if e.downcast_ref::<ilq_trainer::stop::Stopped>().is_some() {
                ExitCode::from(ilq_trainer::stop::Stopped::EXIT_CODE)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}
