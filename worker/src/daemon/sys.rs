//! What the worker measures from the operating system: CPU time of a thread or of the whole
//! process (reported per task in `TaskMetrics.cpu_seconds`), and which I/O errors are the
//! worker's storage's fault rather than the task's.
//!
//! The daemon's only `unsafe`: getrusage and clock_gettime filling a struct through a valid
//! pointer.
#![allow(unsafe_code)]

use std::io;

fn timeval_seconds(tv: libc::timeval) -> f64 {
    tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6
}

fn rusage_seconds(who: libc::c_int) -> f64 {
    // SAFETY: `rusage` is plain old data; all-zero is a valid value, and getrusage writes one
    // through the pointer we pass, which is valid for the duration of the call.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(who, &mut usage) };
    if rc != 0 {
        return 0.0;
    }
    timeval_seconds(usage.ru_utime) + timeval_seconds(usage.ru_stime)
}

/// User + system CPU seconds consumed so far by the calling thread. From
/// `CLOCK_THREAD_CPUTIME_ID`, which includes the time since the thread was last scheduled
/// (getrusage's per-thread figure lags by up to a scheduler tick: too coarse for the few
/// milliseconds of a pipeline stage, `crate::stage`).
pub(crate) fn thread_cpu_seconds() -> f64 {
    // SAFETY: `timespec` is plain old data; clock_gettime writes one through the valid pointer.
    let mut ts: libc::timespec = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return rusage_seconds(libc::RUSAGE_THREAD);
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// User + system CPU seconds consumed so far by the whole process.
#[cfg(test)]
fn process_cpu_seconds() -> f64 {
    rusage_seconds(libc::RUSAGE_SELF)
}

/// Does this I/O error mean the worker's storage is at fault (full, read-only, no
/// permission, not a directory, over quota) rather than the task?
pub(super) fn is_storage_fault(err: &io::Error) -> bool {
    matches!(
        err.raw_os_error(),
        Some(
            libc::ENOSPC
                | libc::EDQUOT
                | libc::EROFS
                | libc::EACCES
                | libc::EPERM
                | libc::ENOTDIR
                | libc::EFBIG
                | libc::EIO
                | libc::ESTALE
        )
    ) || matches!(
        err.kind(),
        io::ErrorKind::StorageFull
            | io::ErrorKind::ReadOnlyFilesystem
            | io::ErrorKind::PermissionDenied
            | io::ErrorKind::NotADirectory
            | io::ErrorKind::QuotaExceeded
            | io::ErrorKind::FileTooLarge
            | io::ErrorKind::StaleNetworkFileHandle
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thread_cpu_time_grows_with_work() {
        let before = thread_cpu_seconds();
        let mut x = 0u64;
        let start = std::time::Instant::now();
        while start.elapsed() < std::time::Duration::from_millis(50) {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(std::hint::black_box(1));
        }
        std::hint::black_box(x);
        let after = thread_cpu_seconds();
        assert!(after > before, "{before} -> {after}");
        assert!(process_cpu_seconds() >= after - before);
    }

    #[test]
    fn storage_faults_are_told_apart_from_task_errors() {
        assert!(is_storage_fault(&io::Error::from_raw_os_error(
            libc::ENOSPC
        )));
        assert!(is_storage_fault(&io::Error::from_raw_os_error(
            libc::ENOTDIR
        )));
        assert!(!is_storage_fault(&io::Error::from_raw_os_error(
            libc::ENOENT
        )));
        assert!(!is_storage_fault(&io::Error::new(
            io::ErrorKind::InvalidData,
            "bad"
        )));
    }
}
