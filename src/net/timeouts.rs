//! Every bound on a wait in the networked layer, by name. A wait that passes its bound ends with
//! an error that names what it waited for; none waits forever.

use std::time::Duration;

/// One link handshake message, and a frame a reconnect promised to replay.
pub const HANDSHAKE: Duration = Duration::from_secs(5);
/// A registration on the coordinator's port, from Challenge to Register.
pub const REGISTER: Duration = Duration::from_secs(10);
/// A connection on a listening port, from accept until it has authenticated (or been refused):
/// it holds one of the port's `transport::UNAUTHENTICATED_SLOTS` that long at most.
pub const UNAUTHENTICATED: Duration = Duration::from_secs(12);
/// A player waiting for the coordinator's Challenge.
pub const CHALLENGE: Duration = Duration::from_secs(30);
/// How long a player keeps dialing the coordinator (it may start after the players under Slurm).
pub const COORDINATOR_CONNECT: Duration = Duration::from_secs(60);
/// Between two dials of the coordinator.
pub const COORDINATOR_REDIAL: Duration = Duration::from_millis(50);
/// Polling for the coordinator's address file, and how long to wait for it.
pub const ADDR_FILE_POLL: Duration = Duration::from_millis(100);
pub const ADDR_FILE: Duration = Duration::from_secs(120);
/// Every player registering at the start of a run.
pub const REGISTRATIONS: Duration = Duration::from_secs(120);
/// Every player's links coming up once it is welcomed.
pub const LINKS_UP: Duration = Duration::from_secs(60);
/// Real time, after the last tick: a restarted player rejoining before the end.
pub const REJOIN_AT_END: Duration = Duration::from_secs(30);
/// The default of --wait-bound: how long a run waits on a player beyond what its faults explain.
pub const WAIT_BOUND: Duration = Duration::from_secs(30);
/// How long a player keeps its state for a coordinator that died (`--coordinator-grace`).
pub const COORDINATOR_GRACE: Duration = Duration::from_secs(30);
/// How often the coordinator looks at its bounds and at rejoins waiting on a checkpoint.
pub const WATCH: Duration = Duration::from_millis(50);
/// A gap between two of the coordinator's looks at its clock (each at most `WATCH` apart) past
/// which its own process is reported stalled: stopped, or not scheduled.
pub const COORDINATOR_STALL: Duration = Duration::from_millis(500);
/// A rejoin waiting for a down owner that may come back with its checkpoint, before its
/// stream is called lost.
pub const REJOIN_WAIT: Duration = Duration::from_secs(30);
/// A coordinator that asked the launcher for its own kill, waiting for it.
pub const BE_KILLED: Duration = Duration::from_secs(10);
/// Garbage floods finishing before the run ends (their refusals must be in the reports).
pub const FLOODS: Duration = Duration::from_secs(120);
/// Final reports, once Finish is sent.
pub const FINAL_REPORTS: Duration = Duration::from_secs(60);
/// A player applying the last frames still in flight before it reports.
pub const DRAIN: Duration = Duration::from_secs(5);
/// A player waiting for the coordinator to hang up after its final report.
pub const HANG_UP: Duration = Duration::from_secs(10);
/// The launcher waiting for a dead player's exit status, and for players to exit at the end.
pub const EXIT_STATUS: Duration = Duration::from_secs(2);
pub const PLAYERS_EXIT: Duration = Duration::from_secs(10);
/// Polling intervals while the coordinator waits on something that sends no message.
pub const POLL_REJOIN: Duration = Duration::from_millis(50);
pub const POLL_FLOODS: Duration = Duration::from_millis(20);
/// A garbage connection: waiting for a reply, and the whole attempt.
pub const GARBAGE_REPLY: Duration = Duration::from_secs(2);
pub const GARBAGE_ATTEMPT: Duration = Duration::from_secs(5);
