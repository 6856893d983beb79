//! How a process that fuses scenes uses memory: glibc's malloc set up for it (one
//! arena), memory freed between tiles handed back, and large buffers on transparent huge
//! pages ([`LargePages`]).

use std::alloc::{GlobalAlloc, Layout, System};

/// Sets the C allocator (glibc's malloc) up for a process that fuses scenes. Call it
/// once, first thing in `main`, before any thread starts.
///
/// - One arena for every thread: [`release_freed_memory`]'s `malloc_trim` cannot shrink
///   the free top of the other threads' arenas, so the buffers that rayon's workers freed
///   (a pass's hash sets, a tile's renders and sums) stayed resident into the next tile:
///   the 8x room peaked at 97-99 MiB, against 87-88 MiB with one arena; the bench room
///   went from 88-89 to 83-86 MiB and room-200 from 159 to 147 MiB, for no job time that
///   paired runs could resolve. Fusion allocates per frame, tile or batch, not per
///   sample, so the one arena's lock is rarely contended.
/// - Fixed thresholds, so that memory goes back to the system only where fusion says
///   ([`release_freed_memory`], at the ends of its stages). By default glibc maps a
///   block of 128 KiB or more on its own until one such is freed, and hands the heap's
///   free top back on every `free` that leaves more than twice that: a tile's rendered
///   views (a few hundred KiB each, a batch of them at a time) came from fresh pages
///   that the kernel faulted in and cleared, view after view. One `lesv fuse` of
///   room-200 took 140-240 k page faults; with blocks under [`LARGE`] from the heap and
///   the heap kept between release points, 80 k; its median job time of 6 paired runs
///   fell from 8.51 to 7.90 s (kernel time 2.44 -> 1.89 s) and its peak RSS from
///   142-144 to 136-137 MiB. In `lesv bench` the room peaked at 76 MiB (78 before) and
///   the 8x room at 79 (81). On a VM whose balloon reports free pages to the host (this
///   project's machines), a fresh page also costs the host a fault: the kernel's page
///   clearing was 7 % of the job's CPU time.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets one of malloc's parameters.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
        libc::mallopt(libc::M_MMAP_THRESHOLD, LARGE as i32);
        libc::mallopt(libc::M_TRIM_THRESHOLD, KEPT_FREE_TOP as i32);
    }
}

/// Free heap the C allocator keeps at its top between [`release_freed_memory`] calls: more
/// than fusion frees between two of them (a batch of rendered views is tens of MiB).
const KEPT_FREE_TOP: usize = 256 << 20;

/// Hands memory freed so far back to the system (glibc keeps freed pages for reuse, so
/// a pass's hash sets or a tile's buffers would otherwise stay resident). Fusion calls it
/// where a stage's buffers are gone and the next stage's differ: after planning, after a
/// tile's rendering, between tiles and at the end.
pub(crate) fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free heap pages to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// The global allocator for a process that fuses scenes (`#[global_allocator]` in
/// `lesv`'s `main`): the system's, except that a block of `LARGE` (4 MiB) or more is an
/// anonymous mapping of its own, advised onto transparent huge pages (2 MiB), and
/// unmapped when freed.
///
/// Fusion allocates its big buffers (a tile's feature sums, decoded frames, rendered
/// views, TSDF levels) afresh per tile or group of frames, and the kernel faulted every
/// 4 KiB page of them in anew: 266 k faults in one `lesv fuse` of the 200-view room (2-core
/// AMD EPYC VM). With these blocks on 2 MiB pages, 211 k (the rest are smaller blocks),
/// and the job's median of 4 paired runs fell from 9.08 to 7.95 s, fusing most of all
/// (its sums, rows of 1 KiB spread over 56 MiB, miss the TLB far less); freed blocks also
/// leave at once, which took the 8x room's peak RSS from 1.15x to 1.04x of the room's.
/// glibc puts its own blocks on huge pages only when told so by the environment at start
/// (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1`), and no maintained crate does this over the
/// system allocator: hence these few lines. Where the kernel keeps huge
/// pages off (`transparent_hugepage=never`), the advice is refused and the mapping keeps
/// 4 KiB pages; elsewhere than Linux, this is the system allocator.
pub struct LargePages;

/// Blocks from this size up get a mapping of their own: well above glibc's own mmap
/// threshold (128 KiB to 32 MiB), so that only buffers of a few huge pages are mapped.
const LARGE: usize = 4 << 20;

#[cfg(target_os = "linux")]
mod mapped {
    use std::ptr::null_mut;

    /// Transparent huge pages' size on x86-64 and most arm64 kernels; a mapping is
    /// rounded up to it, so its end never shares a huge page with anything else.
    const HUGE_PAGE: usize = 2 << 20;

    /// Bytes mapped for a block of `size`, `None` past the address space.
    fn mapped_len(size: usize) -> Option<usize> {
        size.checked_next_multiple_of(HUGE_PAGE)
    }

    /// A fresh zeroed mapping for `size` bytes (null when the kernel refuses one).
    pub(super) fn map(size: usize) -> *mut u8 {
        let Some(len) = mapped_len(size) else {
            return null_mut();
        };
        // SAFETY: a new private anonymous mapping touches no existing memory.
        let p = unsafe {
            libc::mmap(
                null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return null_mut();
        }
        // SAFETY: advice on the mapping just made; refused advice changes nothing.
        unsafe { libc::madvise(p, len, libc::MADV_HUGEPAGE) };
        p.cast()
    }

    /// Unmaps a block [`map`] gave for `size` bytes.
    ///
    /// # Safety
    /// `ptr` came from [`map`] or [`remap`] with this `size`, and is not used after.
    pub(super) unsafe fn unmap(ptr: *mut u8, size: usize) {
        let len = mapped_len(size).expect("mapped with this size");
        // SAFETY: the caller's contract: the whole mapping, no longer used.
        unsafe { libc::munmap(ptr.cast(), len) };
    }

    /// The block [`map`] gave for `old` bytes grown or shrunk to `new` (moved by the
    /// kernel, not copied, when it must move); null, with the block unchanged, when
    /// the kernel refuses.
    ///
    /// # Safety
    /// As for [`unmap`]; on success, `ptr` is not used after.
    pub(super) unsafe fn remap(ptr: *mut u8, old: usize, new: usize) -> *mut u8 {
        let (Some(old_len), Some(new_len)) = (mapped_len(old), mapped_len(new)) else {
            return null_mut();
        };
        if old_len == new_len {
            return ptr;
        }
        // SAFETY: the caller's contract: `ptr` is a whole mapping of `old_len` bytes.
        let p = unsafe { libc::mremap(ptr.cast(), old_len, new_len, libc::MREMAP_MAYMOVE) };
        if p == libc::MAP_FAILED {
            null_mut()
        } else {
            p.cast()
        }
    }
}

/// Whether a block of `layout` is mapped on its own (page alignment at most: a mapping
/// has no more).
#[cfg(target_os = "linux")]
fn is_large(layout: Layout) -> bool {
    layout.size() >= LARGE && layout.align() <= 4096
}

#[cfg(not(target_os = "linux"))]
fn is_large(_: Layout) -> bool {
    false
}

// SAFETY: every block is the system allocator's, or a mapping of its own that only
// `dealloc` and `realloc` of a large layout (the one it was made for) unmap or move.
unsafe impl GlobalAlloc for LargePages {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        #[cfg(target_os = "linux")]
        if is_large(layout) {
            return mapped::map(layout.size());
        }
        // SAFETY: forwarded with the caller's contract.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if is_large(layout) {
            // SAFETY: the caller's contract; a fresh anonymous mapping reads as zeros.
            return unsafe { self.alloc(layout) };
        }
        // SAFETY: forwarded with the caller's contract.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        #[cfg(target_os = "linux")]
        if is_large(layout) {
            // SAFETY: a large layout's block is a mapping of its own, freed once.
            return unsafe { mapped::unmap(ptr, layout.size()) };
        }
        // SAFETY: forwarded with the caller's contract.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees `new_size`, rounded to the alignment, fits.
        let new = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        match (is_large(layout), is_large(new)) {
            // SAFETY: forwarded with the caller's contract.
            (false, false) => unsafe { System.realloc(ptr, layout, new_size) },
            #[cfg(target_os = "linux")]
            // SAFETY: a large layout's block is a mapping of that size.
            (true, true) => unsafe { mapped::remap(ptr, layout.size(), new_size) },
            _ => {
                // SAFETY: `new` has a non-zero size (one side is large, the other at
                // least one byte); the old block holds `layout.size()` bytes and the new
                // one `new_size`, and the two are distinct.
                unsafe {
                    let p = self.alloc(new);
                    if !p.is_null() {
                        std::ptr::copy_nonoverlapping(ptr, p, layout.size().min(new_size));
                        self.dealloc(ptr, layout);
                    }
                    p
                }
            }
        }
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    /// The address range a line of /proc/self/smaps opens, if it opens a mapping.
    fn range(line: &str) -> Option<std::ops::Range<usize>> {
        let (lo, hi) = line.split(' ').next()?.split_once('-')?;
        Some(usize::from_str_radix(lo, 16).ok()?..usize::from_str_radix(hi, 16).ok()?)
    }

    /// The smaps entry of the mapping holding `ptr`: its lines up to the next mapping.
    fn smaps_of(ptr: *const u8) -> String {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap();
        let mut lines = smaps.lines();
        while let Some(line) = lines.next() {
            if range(line).is_some_and(|r| r.contains(&(ptr as usize))) {
                let entry: Vec<&str> = lines.take_while(|l| range(l).is_none()).collect();
                return entry.join("\n");
            }
        }
        panic!("no mapping holds {ptr:?}");
    }

    #[test]
    fn large_blocks_are_huge_page_mappings_that_keep_their_bytes_through_realloc() {
        let large = Layout::from_size_align(LARGE + 12_345, 8).unwrap();
        // SAFETY: the layouts are non-zero; each block is used within its size and freed
        // once, with the layout it has then.
        unsafe {
            let p = LargePages.alloc_zeroed(large);
            assert!(!p.is_null());
            let zeros = std::slice::from_raw_parts(p, large.size());
            assert!(zeros.iter().all(|&b| b == 0));
            // Its own mapping, advised onto huge pages, when the kernel allows them.
            let thp = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled")
                .unwrap_or_default();
            if !thp.contains("[never]") && !thp.is_empty() {
                let smaps = smaps_of(p);
                assert!(
                    smaps.contains("VmFlags:") && smaps.contains(" hg"),
                    "{smaps}"
                );
            }
            for i in 0..large.size() {
                *p.add(i) = (i % 251) as u8;
            }
            // Grown past its mapping (moved or not), then shrunk below LARGE and back.
            let grown = LargePages.realloc(p, large, 3 * LARGE);
            assert!(!grown.is_null());
            let kept = |q: *mut u8, n: usize| (0..n).all(|i| *q.add(i) == (i % 251) as u8);
            assert!(kept(grown, large.size()));
            let grown_layout = Layout::from_size_align(3 * LARGE, 8).unwrap();
            let small = LargePages.realloc(grown, grown_layout, 1000);
            assert!(!small.is_null() && kept(small, 1000));
            let small_layout = Layout::from_size_align(1000, 8).unwrap();
            let again = LargePages.realloc(small, small_layout, LARGE);
            assert!(!again.is_null() && kept(again, 1000));
            LargePages.dealloc(again, Layout::from_size_align(LARGE, 8).unwrap());
            // Small and over-aligned blocks are the system allocator's.
            let aligned = Layout::from_size_align(LARGE, 1 << 16).unwrap();
            let q = LargePages.alloc(aligned);
            assert!(!q.is_null() && (q as usize).is_multiple_of(1 << 16));
            LargePages.dealloc(q, aligned);
        }
    }

    /// This thread's minor page faults so far.
    #[cfg(target_env = "gnu")]
    fn faults() -> i64 {
        // SAFETY: all zeros is a valid rusage, and getrusage only writes the one given.
        let usage = unsafe {
            let mut usage: libc::rusage = std::mem::zeroed();
            assert_eq!(libc::getrusage(libc::RUSAGE_THREAD, &mut usage), 0);
            usage
        };
        usage.ru_minflt as i64
    }

    #[test]
    #[cfg(target_env = "gnu")]
    fn a_freed_batch_of_views_is_reused_not_faulted_in_again() {
        // In a process of its own: another test's `malloc_trim` (every fused scene ends
        // with one) would hand this one's freed heap back between its batches.
        const CHILD: &str = "LESV_MALLOC_TEST_CHILD";
        const NAME: &str = "memory::tests::a_freed_batch_of_views_is_reused_not_faulted_in_again";
        if std::env::var_os(CHILD).is_none() {
            let out = std::process::Command::new(std::env::current_exe().unwrap())
                .args(["--exact", NAME, "--test-threads=1"])
                .env(CHILD, "1")
                .output()
                .unwrap();
            let (stdout, stderr) = (
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr),
            );
            assert!(
                out.status.success() && stdout.contains("1 passed"),
                "{stdout}\n{stderr}"
            );
            return;
        }
        tune_allocator();
        // A tile's batch of rendered views: blocks of a few hundred KiB, written, then
        // all freed. glibc's defaults hand the freed top back and fault it in again
        // for the next batch (32 x 128 pages a batch).
        let batch = || {
            let views: Vec<Vec<u8>> = (1..=32).map(|i| vec![i as u8; 512 << 10]).collect();
            std::hint::black_box(&views);
        };
        batch();
        let before = faults();
        (0..4).for_each(|_| batch());
        let again = faults() - before;
        assert!(
            again < 1000,
            "{again} page faults for four batches the heap held"
        );
    }
}
