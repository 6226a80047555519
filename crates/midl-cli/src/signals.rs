//! SIGTERM and SIGINT during `midl pretrain` and `midl finetune`.
//!
//! The first of either sets the run's stop request ([`RunControl::stop`]): the run stops at the
//! next point where it can write a checkpoint (the end of the episode it is in), writes one, and `midl` exits with 128 plus the signal's number, 143
//! for SIGTERM and 130 for SIGINT, the status a shell gives a process killed by that signal. A
//! job script can so tell a stop with a checkpoint from a failure, and requeue the run (`midl
//! pretrain --resume DIR` continues it to the bytes of a run never stopped). A second SIGINT
//! quits at once with 130, for a Ctrl-C that should not wait; a second SIGTERM changes
//! nothing, since a batch system may send it both to every process of a job and, forwarded,
//! through the job's script.
//!
//! [`RunControl::stop`]: midl_agents::RunControl::stop

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use signal_hook::consts::{SIGINT, SIGTERM};
use signal_hook::flag;

/// The handlers of one process: the stop request and the signal that set it.
#[derive(Debug)]
pub struct Stop {
    requested: Arc<AtomicBool>,
    /// The number of the signal that came last (0 before any).
    signal: Arc<AtomicUsize>,
}

impl Stop {
    /// Installs the handlers for SIGTERM and SIGINT.
    pub fn install() -> Result<Stop> {
        let stop = Stop {
            requested: Arc::new(AtomicBool::new(false)),
            signal: Arc::new(AtomicUsize::new(0)),
        };
        // Registered first, so that it acts on the second SIGINT only: the first finds the
        // request unset and sets it below.
        flag::register_conditional_shutdown(SIGINT, exit_code(SIGINT).into(), stop.flag())
            .context("installing the SIGINT handler")?;
        for signal in [SIGTERM, SIGINT] {
            let number = usize::try_from(signal).expect("signal numbers are positive");
            flag::register_usize(signal, Arc::clone(&stop.signal), number)
                .context("installing a signal handler")?;
            flag::register(signal, stop.flag()).context("installing a signal handler")?;
        }
        Ok(stop)
    }

    /// The stop request, for [`midl_agents::RunControl::stop`].
    pub fn flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.requested)
    }

    /// When `err` is a run stopped by this request: prints where its checkpoint is and how to
    /// continue, and returns the exit status (143 or 130). `None` for any other error.
    pub fn report(&self, err: &anyhow::Error) -> Option<u8> {
        let (path, step) = err.chain().find_map(|e| match e.downcast_ref() {
            Some(midl_agents::Error::Stopped { path, step }) => Some((path, *step)),
            _ => None,
        })?;
        if !self.requested.load(Ordering::SeqCst) {
            return None;
        }
        let signal = i32::try_from(self.signal.load(Ordering::SeqCst)).unwrap_or(SIGTERM);
        let run = path.parent().unwrap_or(path);
        eprintln!(
            "midl: {} at step {step}: checkpoint written to {}; `--resume {}` continues the run",
            name(signal),
            path.display(),
            run.display()
        );
        Some(exit_code(signal))
    }
}

/// The signal's name for the message.
fn name(signal: i32) -> &'static str {
    match signal {
        SIGINT => "stopped by SIGINT",
        _ => "stopped by SIGTERM",
    }
}

/// 128 plus the signal's number: 143 for SIGTERM, 130 for SIGINT.
fn exit_code(signal: i32) -> u8 {
    match signal {
        SIGINT => 130,
        _ => 143,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_exit_codes_are_those_of_a_shell() {
        assert_eq!(exit_code(SIGTERM), 128 + 15);
        assert_eq!(exit_code(SIGINT), 128 + 2);
    }

    #[test]
    fn only_a_requested_stop_is_reported_as_one() {
        let stop = Stop {
            requested: Arc::new(AtomicBool::new(false)),
            signal: Arc::new(AtomicUsize::new(0)),
        };
        let stopped = || {
            anyhow::Error::new(midl_agents::Error::Stopped {
                path: "runs/x/checkpoint".into(),
                step: 7,
            })
            .context("pretraining into runs/x")
        };
        assert_eq!(stop.report(&stopped()), None, "no signal came");
        stop.requested.store(true, Ordering::SeqCst);
        stop.signal
            .store(usize::try_from(SIGINT).unwrap(), Ordering::SeqCst);
        assert_eq!(stop.report(&stopped()), Some(130));
        stop.signal
            .store(usize::try_from(SIGTERM).unwrap(), Ordering::SeqCst);
        assert_eq!(stop.report(&stopped()), Some(143));
        assert_eq!(stop.report(&anyhow::anyhow!("other")), None);
    }
}
