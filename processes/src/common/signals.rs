//! Termination requests (SIGINT, SIGTERM) as a flag the stage loops read between waits.
//! Hand-written because it is a dozen lines over `sigaction`, and iceoryx2's own handling
//! would end a WaitSet's wait without telling which signal came.

use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    TERMINATED.store(true, Ordering::SeqCst);
}

/// Installs the handler for SIGINT and SIGTERM (without SA_RESTART, so a blocking wait
/// returns and the loop sees the flag).
pub fn install() {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: the handler only stores to an atomic, which is async-signal-safe; the
        // sigaction struct is fully initialised before the call.
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_signal as *const () as usize;
            libc::sigemptyset(&mut action.sa_mask);
            action.sa_flags = 0;
            libc::sigaction(sig, &action, std::ptr::null_mut());
        }
    }
}

pub fn terminated() -> bool {
    TERMINATED.load(Ordering::SeqCst)
}

/// Asks the loops to stop, as a signal would (tests, end of a recording).
pub fn request_stop() {
    TERMINATED.store(true, Ordering::SeqCst);
}
