//! Mapped shards that shrink under us. A shard is verified when it is mapped, but the file
//! can still be truncated afterwards (by someone else: published volumes are never
//! rewritten by lesv), and reading a mapped page past the file's new end raises SIGBUS,
//! which would kill the whole server for one scene's file.
//!
//! Why a handler and not reads through `pread`: scans read the mapping in place at
//! memory speed (README, Performance), and a size check before each read cannot close
//! the window between the check and the read. So every shard mapping is registered here,
//! and a SIGBUS whose address lies inside one is turned into an error for that scene
//! only: the handler maps zero pages over the rest of that mapping (the faulting read
//! then sees zeros), marks the mapping faulted, and returns. Queries check the mark after
//! reading and answer DATA_LOSS; the catalog then drops the scene. A SIGBUS anywhere else
//! goes to the handler that was installed before (Rust's stack-overflow report, or the
//! default action).
//!
//! The handler touches only atomics and calls `mmap`, a plain system call.

use std::sync::Once;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Mappings watched at once; past this, a mapping is served unwatched (and logged).
const SLOTS: usize = 4096;

struct Slot {
    claimed: AtomicBool,
    start: AtomicUsize,
    len: AtomicUsize,
    faulted: AtomicBool,
}

#[allow(clippy::declare_interior_mutable_const)] // only used to initialise the table
const EMPTY: Slot = Slot {
    claimed: AtomicBool::new(false),
    start: AtomicUsize::new(0),
    len: AtomicUsize::new(0),
    faulted: AtomicBool::new(false),
};

static TABLE: [Slot; SLOTS] = [EMPTY; SLOTS];
static INSTALL: Once = Once::new();
/// The SIGBUS action before ours (written once, before ours is installed).
static mut PREVIOUS: Option<libc::sigaction> = None;

/// One registered mapping; unregistered on drop (drop it before unmapping).
#[derive(Debug)]
pub struct Watched(Option<usize>);

impl Watched {
    /// Whether a read of this mapping went past the file's end.
    pub fn faulted(&self) -> bool {
        self.0
            .is_some_and(|i| TABLE[i].faulted.load(Ordering::Acquire))
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        if let Some(i) = self.0 {
            let slot = &TABLE[i];
            slot.len.store(0, Ordering::Release);
            slot.start.store(0, Ordering::Release);
            slot.faulted.store(false, Ordering::Release);
            slot.claimed.store(false, Ordering::Release);
        }
    }
}

/// Watches the mapping `[start, start + len)`.
pub fn watch(start: *const u8, len: usize) -> Watched {
    INSTALL.call_once(install);
    if len == 0 {
        return Watched(None);
    }
    for (i, slot) in TABLE.iter().enumerate() {
        if slot
            .claimed
            .compare_exchange(false, true, Ordering::AcqRel, Ordering::Relaxed)
            .is_ok()
        {
            slot.faulted.store(false, Ordering::Release);
            slot.start.store(start as usize, Ordering::Release);
            slot.len.store(len, Ordering::Release);
            return Watched(Some(i));
        }
    }
    tracing::warn!(
        slots = SLOTS,
        "more shard mappings than can be watched; a shard truncated on disk could stop the server"
    );
    Watched(None)
}

fn install() {
    // SAFETY: plain libc calls with zeroed, then filled, sigaction structs. PREVIOUS is
    // written here once, before our handler (its only reader) can run.
    unsafe {
        let mut ours: libc::sigaction = std::mem::zeroed();
        ours.sa_sigaction = on_sigbus as *const () as usize;
        ours.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK;
        libc::sigemptyset(&mut ours.sa_mask);
        let mut previous: libc::sigaction = std::mem::zeroed();
        if libc::sigaction(libc::SIGBUS, &ours, &mut previous) != 0 {
            tracing::warn!("cannot install the SIGBUS handler for mapped shards");
            return;
        }
        *std::ptr::addr_of_mut!(PREVIOUS) = Some(previous);
    }
}

extern "C" fn on_sigbus(
    signal: libc::c_int,
    info: *mut libc::siginfo_t,
    context: *mut libc::c_void,
) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    for slot in &TABLE {
        let len = slot.len.load(Ordering::Acquire);
        let start = slot.start.load(Ordering::Acquire);
        if len == 0 || addr < start || addr >= start + len {
            continue;
        }
        // SAFETY: sysconf and mmap are system calls. MAP_FIXED over pages of a mapping we
        // own (registered, still mapped: unregistering happens before unmapping) replaces
        // them with zero pages; nothing else lives in that range.
        unsafe {
            let page = libc::sysconf(libc::_SC_PAGESIZE).max(4096) as usize;
            let from = addr & !(page - 1);
            let end = start + len;
            let mapped = libc::mmap(
                from as *mut libc::c_void,
                end - from,
                libc::PROT_READ,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_FIXED,
                -1,
                0,
            );
            if mapped != libc::MAP_FAILED {
                slot.faulted.store(true, Ordering::Release);
                return; // the read is retried and sees zeros
            }
        }
        break;
    }
    // Not ours: hand it to the previous handler, or restore the default and re-fault.
    // SAFETY: PREVIOUS was written before this handler was installed.
    unsafe {
        match *std::ptr::addr_of!(PREVIOUS) {
            Some(previous)
                if previous.sa_sigaction != libc::SIG_DFL
                    && previous.sa_sigaction != libc::SIG_IGN =>
            {
                if previous.sa_flags & libc::SA_SIGINFO != 0 {
                    let handler: extern "C" fn(
                        libc::c_int,
                        *mut libc::siginfo_t,
                        *mut libc::c_void,
                    ) = std::mem::transmute(previous.sa_sigaction);
                    handler(signal, info, context);
                } else {
                    let handler: extern "C" fn(libc::c_int) =
                        std::mem::transmute(previous.sa_sigaction);
                    handler(signal);
                }
            }
            _ => {
                let mut default: libc::sigaction = std::mem::zeroed();
                default.sa_sigaction = libc::SIG_DFL;
                libc::sigaction(libc::SIGBUS, &default, std::ptr::null_mut());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn reading_a_watched_mapping_past_a_truncated_end_marks_it_instead_of_crashing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f");
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) } as usize;
        std::fs::File::create(&path)
            .unwrap()
            .write_all(&vec![7u8; page * 4])
            .unwrap();
        let file = std::fs::File::open(&path).unwrap();
        let map = unsafe { memmap2::Mmap::map(&file) }.unwrap();
        let watched = watch(map.as_ptr(), map.len());
        assert_eq!(map[page * 3], 7);
        assert!(!watched.faulted());
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(page as u64)
            .unwrap();
        // Past the new end: zeros, not a dead process.
        let tail = std::hint::black_box(&map[..])[page * 3];
        assert_eq!(tail, 0);
        assert!(watched.faulted());
        assert_eq!(map[0], 7, "pages before the end keep their bytes");
        drop(watched);
    }
}
