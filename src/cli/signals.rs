//! The process's signals, which the binary owns: Ctrl-C and SIGTERM stop a run cleanly, with
//! what it measured, through the library's [`Shutdown`].

use crate::net::launch::{Interrupt, Shutdown};
use tokio::signal::unix::{signal, SignalKind};

/// A shutdown on SIGINT or SIGTERM. The handlers are installed when the launcher first waits on
/// it, once the run is underway: a signal during the set-up (a scenario tuned first, say) still
/// ends the process at once, and nothing has been started that would outlive it.
pub fn shutdown() -> Shutdown {
    Shutdown::new(interrupted())
}

async fn interrupted() -> Interrupt {
    let mut term = match signal(SignalKind::terminate()) {
        Ok(t) => Some(t),
        Err(e) => {
            tracing::warn!("no SIGTERM handler ({e}): only Ctrl-C stops the run cleanly");
            None
        }
    };
    let terminated = async {
        match term.as_mut() {
            Some(t) => t.recv().await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        Ok(()) = tokio::signal::ctrl_c() => Interrupt::Sigint,
        Some(()) = terminated => Interrupt::Sigterm,
        else => std::future::pending().await,
    }
}
