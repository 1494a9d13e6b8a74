//! How a run is stopped from outside. The binary owns the signals and hands the launcher a
//! [`Shutdown`]; the launcher's loops wait on it beside everything else, and a stop ends the run
//! like any other reason to end it early: every player is stopped and the coordinator hands
//! back what it measured.

use std::future::Future;
use std::pin::Pin;

/// What stopped a run from outside.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interrupt {
    /// Ctrl-C.
    Sigint,
    Sigterm,
}

impl Interrupt {
    pub fn name(self) -> &'static str {
        match self {
            Self::Sigint => "SIGINT",
            Self::Sigterm => "SIGTERM",
        }
    }
}

impl std::fmt::Display for Interrupt {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A stop that may come, from a future the caller supplies (the binary's signal handlers).
/// The future is first polled when the launcher first waits, so handlers it installs on its
/// first poll take over only once the run is underway.
pub struct Shutdown {
    source: Option<Pin<Box<dyn Future<Output = Interrupt> + Send>>>,
}

impl Shutdown {
    pub fn new(source: impl Future<Output = Interrupt> + Send + 'static) -> Self {
        Self { source: Some(Box::pin(source)) }
    }

    /// No stop from outside (benchmarks, tests): a signal keeps its default action.
    pub fn never() -> Self {
        Self { source: None }
    }

    /// The stop, delivered once: the wait that sees it returns it, and later waits never end,
    /// so a loop that is already ending the run does not hear it again. Cancel-safe: the
    /// source lives here between waits.
    pub async fn recv(&mut self) -> Interrupt {
        let Some(source) = self.source.as_mut() else { return std::future::pending().await };
        let stop = source.await;
        self.source = None;
        stop
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn poll_once<F: Future>(f: F) -> Option<F::Output> {
        let mut f = std::pin::pin!(f);
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        match f.as_mut().poll(&mut cx) {
            std::task::Poll::Ready(v) => Some(v),
            std::task::Poll::Pending => None,
        }
    }

    #[test]
    fn a_stop_is_delivered_once_and_never_is_never() {
        let mut s = Shutdown::new(async { Interrupt::Sigterm });
        assert_eq!(poll_once(s.recv()), Some(Interrupt::Sigterm));
        assert_eq!(poll_once(s.recv()), None);
        assert_eq!(poll_once(Shutdown::never().recv()), None);
        assert_eq!(Interrupt::Sigint.to_string(), "SIGINT");
    }

    #[test]
    fn a_wait_cancelled_before_the_stop_keeps_its_source() {
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let mut s = Shutdown::new(async move {
            let _ = rx.await;
            Interrupt::Sigint
        });
        assert_eq!(poll_once(s.recv()), None);
        tx.send(()).unwrap();
        assert_eq!(poll_once(s.recv()), Some(Interrupt::Sigint));
    }
}
