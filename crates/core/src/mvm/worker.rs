//! A [`FactoredMvm`] on a persistent worker thread, so that the MVM of one frame runs while the
//! calling thread does other work of the same frame (the CNN of CNN+MVM).
//!
//! [`MvmWorker::apply_overlapped`] copies the input into the worker's own buffer, publishes the
//! call and runs `work` on the caller. Whoever of the two claims the call first (one atomic
//! compare-exchange) computes it: normally the worker, while `work` runs; if the worker has not
//! started by the time `work` returns (parked, or descheduled on a busy machine), the caller
//! computes it itself. If the worker has claimed the call but not finished it within its
//! patience (twice its usual time plus [`PATIENCE_SLACK`] after the call was published: it was
//! descheduled mid-call), the caller computes it too, from its own copy of the weights, and
//! the worker's late result is dropped; until the worker is done with that call, the calls
//! run on the caller alone. Nothing of the caller's is ever borrowed by the worker, so a worker
//! descheduled mid-MVM costs the caller at most its patience plus one MVM, not the length of
//! the preemption (a block of shared work, below, that the worker holds when it is descheduled
//! is still waited for). Either way the result has the same bits. The worker busy-waits for
//! the next call for `spin` after each one (yielding now and then), then parks. No heap
//! allocation, lock or thread spawn per call.
//!
//! While it spins between calls the worker also takes blocks of other work that the caller
//! shares through an [`MvmHelper`] (in CNN+MVM: blocks of the int8 CNN's conv3..conv5 and fc).
//! The caller publishes the blocks, both threads claim them one at a time (one
//! compare-exchange each), and [`MvmHelper`]'s `run` returns once every block is done and the
//! worker has let go of the job.

use super::factored::FactoredMvm;
use crate::cnn::BlockRunner;
use crate::error::{Error, Result};
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicU8, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Call status codes.
const OK: u8 = 0;
const FAILED: u8 = 1;

/// Added to twice the worker's usual MVM time to give its patience (see the module docs).
pub const PATIENCE_SLACK: Duration = Duration::from_micros(50);

struct Shared {
    mvm: FactoredMvm,
    /// Generation of the latest call (0: none yet).
    seq: AtomicU64,
    /// Generation of the latest call claimed (by the worker or the caller).
    claim: AtomicU64,
    /// Generation of the latest call finished by the worker.
    done: AtomicU64,
    /// Status of the latest finished call.
    status: AtomicU8,
    /// The input of the latest published call (`n_cols`): written by the caller only while
    /// the worker holds no call, read by the worker only after claiming the call.
    input: UnsafeCell<Vec<f32>>,
    /// The worker's result (`n_rows`): written by the worker during a call it claimed, read by
    /// the caller only once `done` has reached that call (and never for an abandoned one).
    result: UnsafeCell<Vec<f32>>,
    /// Wall time of the worker's latest MVM (ns).
    last_ns: AtomicU64,
    sleeping: AtomicBool,
    stop: AtomicBool,
    spin: Duration,
    /// The shared job of [`MvmHelper::run`]: the next unclaimed block, or [`NO_HELP`].
    help_next: AtomicUsize,
    /// Its number of blocks, blocks finished, and `*const &(dyn Fn(usize) + Sync)`.
    help_blocks: AtomicUsize,
    help_done: AtomicUsize,
    help_job: AtomicPtr<()>,
    /// Set by the worker while it may claim or run a block of a shared job.
    helping: AtomicBool,
    /// Test hook: the worker waits while this is set, after claiming a call.
    #[cfg(test)]
    stall: AtomicBool,
}

// SAFETY: everything but `input` and `result` is atomic or immutable (`FactoredMvm` is `Sync`);
// those two are only touched under the call protocol described at their fields: the caller
// writes `input` only when the worker holds no call (it finished or skipped every call it
// could claim, see `MvmWorker::abandoned`), and reads `result` only for a call the worker
// finished, before it publishes another.
unsafe impl Sync for Shared {}

/// `help_next` when no job is shared.
const NO_HELP: usize = usize::MAX;

impl Shared {
    /// Claims the next block of the shared job (`None`: none left, or no job).
    fn claim_block(&self) -> Option<usize> {
        let mut b = self.help_next.load(Ordering::SeqCst);
        loop {
            if b == NO_HELP || b >= self.help_blocks.load(Ordering::SeqCst) {
                return None;
            }
            match self
                .help_next
                .compare_exchange_weak(b, b + 1, Ordering::SeqCst, Ordering::SeqCst)
            {
                Ok(_) => return Some(b),
                Err(x) => b = x,
            }
        }
    }

    /// Worker side: runs blocks of the shared job while there are any.
    fn help(&self) {
        self.helping.store(true, Ordering::SeqCst);
        while let Some(b) = self.claim_block() {
            // SAFETY: the caller published `help_job` (a reference to its `&dyn Fn`, alive
            // until its `run` returns) before `help_next`; a claimed block keeps it waiting for
            // `help_done`, and after that it waits for `helping` to clear before returning.
            let f = unsafe {
                *(self.help_job.load(Ordering::SeqCst) as *const &(dyn Fn(usize) + Sync))
            };
            f(b);
            self.help_done.fetch_add(1, Ordering::SeqCst);
        }
        self.helping.store(false, Ordering::SeqCst);
    }
}

/// The caller's side of a worker's shared jobs: a [`BlockRunner`] whose blocks run on the
/// calling thread and, while it is idle between MVM calls, on the worker. The same bits as
/// running every block on one thread, whenever each block's result does not depend on the
/// thread that computes it.
pub struct MvmHelper {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for MvmHelper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MvmHelper").finish_non_exhaustive()
    }
}

impl BlockRunner for MvmHelper {
    fn run(&self, blocks: usize, f: &(dyn Fn(usize) + Sync)) {
        let sh = &*self.shared;
        if blocks == 0 {
            return;
        }
        // Only one run at a time per worker (another thread's run waits here).
        while sh.help_next.load(Ordering::SeqCst) != NO_HELP
            || sh
                .help_blocks
                .compare_exchange(0, blocks, Ordering::SeqCst, Ordering::SeqCst)
                .is_err()
        {
            std::hint::spin_loop();
        }
        sh.help_job.store(
            &f as *const &(dyn Fn(usize) + Sync) as *mut (),
            Ordering::SeqCst,
        );
        sh.help_done.store(0, Ordering::SeqCst);
        sh.help_next.store(0, Ordering::SeqCst);
        while let Some(b) = sh.claim_block() {
            f(b);
            sh.help_done.fetch_add(1, Ordering::SeqCst);
        }
        while sh.help_done.load(Ordering::SeqCst) < blocks {
            std::hint::spin_loop();
        }
        // Retire the job, then wait until the worker cannot be reading it.
        sh.help_next.store(NO_HELP, Ordering::SeqCst);
        while sh.helping.load(Ordering::SeqCst) {
            std::hint::spin_loop();
        }
        sh.help_blocks.store(0, Ordering::SeqCst);
    }
}

/// A [`FactoredMvm`] applied by a persistent worker thread (see the module docs).
pub struct MvmWorker {
    shared: Arc<Shared>,
    handle: Option<JoinHandle<()>>,
    gen: u64,
    /// The caller's own applier (same weights, its own scratch).
    local: FactoredMvm,
    /// A call the worker claimed and the caller stopped waiting for: until `done` reaches it,
    /// the worker is busy and calls run on the caller.
    abandoned: Option<u64>,
    /// Smoothed wall time of the worker's MVM (ns).
    usual_ns: f64,
}

impl std::fmt::Debug for MvmWorker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MvmWorker")
            .field("mvm", &self.shared.mvm)
            .finish()
    }
}

impl MvmWorker {
    /// Moves `mvm` to a new worker thread that spins for `spin` after each call before parking.
    pub fn new(mvm: FactoredMvm, spin: Duration) -> Result<Self> {
        let local = mvm.try_clone()?;
        let (n, m) = (mvm.n_cols(), mvm.n_rows());
        // The patience starts from the best of three calls here.
        let mut out = vec![0f32; m];
        let zeros = vec![0f32; n];
        let mut best = f64::INFINITY;
        for _ in 0..3 {
            let t = Instant::now();
            local.apply(&zeros, &mut out)?;
            best = best.min(t.elapsed().as_nanos() as f64);
        }
        let shared = Arc::new(Shared {
            mvm,
            seq: AtomicU64::new(0),
            claim: AtomicU64::new(0),
            done: AtomicU64::new(0),
            status: AtomicU8::new(OK),
            input: UnsafeCell::new(zeros),
            result: UnsafeCell::new(out),
            last_ns: AtomicU64::new(0),
            sleeping: AtomicBool::new(false),
            stop: AtomicBool::new(false),
            spin,
            help_next: AtomicUsize::new(NO_HELP),
            help_blocks: AtomicUsize::new(0),
            help_done: AtomicUsize::new(0),
            help_job: AtomicPtr::new(std::ptr::null_mut()),
            helping: AtomicBool::new(false),
            #[cfg(test)]
            stall: AtomicBool::new(false),
        });
        let sh = shared.clone();
        let handle = std::thread::Builder::new()
            .name("nlwfs-mvm-worker".into())
            .spawn(move || worker_loop(&sh))
            .map_err(|e| Error::value("threads", format!("cannot start the MVM worker: {e}")))?;
        Ok(MvmWorker {
            shared,
            handle: Some(handle),
            gen: 0,
            local,
            abandoned: None,
            usual_ns: best,
        })
    }

    /// A handle through which the calling thread shares blocks of work with this worker (see
    /// the module docs). No heap allocation.
    pub fn helper(&self) -> MvmHelper {
        MvmHelper {
            shared: self.shared.clone(),
        }
    }

    /// Actuators (outputs).
    pub fn n_rows(&self) -> usize {
        self.shared.mvm.n_rows()
    }
    /// Measurements (inputs).
    pub fn n_cols(&self) -> usize {
        self.shared.mvm.n_cols()
    }

    /// `out = G^-1 (A^T s)` on the worker while `work` runs on the calling thread; returns
    /// `work`'s result once both are done. Errors (wrong lengths, non-finite `s`) are found
    /// before anything runs. No heap allocation.
    pub fn apply_overlapped<T>(
        &mut self,
        s: &[f32],
        out: &mut [f32],
        work: impl FnOnce() -> T,
    ) -> Result<T> {
        let sh = &*self.shared;
        if s.len() != sh.mvm.n_cols() {
            return Err(Error::shape("s", sh.mvm.n_cols(), s.len()));
        }
        if out.len() != sh.mvm.n_rows() {
            return Err(Error::shape("out", sh.mvm.n_rows(), out.len()));
        }
        if !crate::kernels::all_finite(s) {
            return Err(Error::NonFinite("s"));
        }
        let handle = self
            .handle
            .as_ref()
            .ok_or_else(|| Error::value("mvm worker", "stopped"))?;
        if let Some(p) = self.abandoned {
            if sh.done.load(Ordering::Acquire) < p {
                // The worker is still on a call it was too late for: this one runs here.
                let t = work();
                return self.local.apply(s, out).map(|()| t);
            }
            self.abandoned = None;
        }
        let gen = self.gen + 1;
        // SAFETY: the worker holds no call (`abandoned` is clear: it finished or skipped every
        // call it could claim), and it reads `input` only after claiming `gen`, which it can
        // only do after the `seq` store below (SeqCst, which orders this write before it).
        unsafe { (*sh.input.get()).copy_from_slice(s) };
        sh.seq.store(gen, Ordering::SeqCst);
        if sh.sleeping.load(Ordering::SeqCst) {
            handle.thread().unpark();
        }
        self.gen = gen;
        let published = Instant::now();
        let t = work();
        if sh
            .claim
            .compare_exchange(gen - 1, gen, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            // The worker has not started: compute here (it will skip this call).
            return self.local.apply(s, out).map(|()| t);
        }
        // The worker claimed it: wait for it, within its patience.
        let patience = Duration::from_nanos((2.0 * self.usual_ns) as u64) + PATIENCE_SLACK;
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) != gen {
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && published.elapsed() > patience {
                // Descheduled mid-call (or gone): compute here; its late result is dropped.
                self.abandoned = Some(gen);
                return self.local.apply(s, out).map(|()| t);
            }
            if spins.is_multiple_of(4096) {
                std::thread::yield_now();
            }
        }
        match sh.status.load(Ordering::Acquire) {
            OK => {
                // SAFETY: `done == gen`: the worker wrote `result` for this call and holds no
                // call now; none is published before this read.
                out.copy_from_slice(unsafe { &*sh.result.get() });
                let ns = sh.last_ns.load(Ordering::Relaxed) as f64;
                self.usual_ns = 0.9 * self.usual_ns + 0.1 * ns;
                Ok(t)
            }
            _ => Err(Error::value("mvm worker", "the factored MVM failed")),
        }
    }

    /// [`MvmWorker::apply_overlapped`] with nothing to overlap.
    pub fn apply(&mut self, s: &[f32], out: &mut [f32]) -> Result<()> {
        self.apply_overlapped(s, out, || ())
    }
}

fn worker_loop(sh: &Shared) {
    let mut last = 0u64;
    loop {
        let mut t0 = Instant::now();
        let mut spins = 0u32;
        loop {
            if sh.seq.load(Ordering::Acquire) != last || sh.stop.load(Ordering::Relaxed) {
                break;
            }
            if sh.help_next.load(Ordering::Relaxed) != NO_HELP {
                sh.help();
                t0 = Instant::now();
            }
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(4096) {
                std::thread::yield_now();
            }
            if spins.is_multiple_of(256) && t0.elapsed() >= sh.spin {
                sh.sleeping.store(true, Ordering::SeqCst);
                if sh.seq.load(Ordering::SeqCst) == last && !sh.stop.load(Ordering::SeqCst) {
                    std::thread::park();
                }
                sh.sleeping.store(false, Ordering::SeqCst);
                t0 = Instant::now();
            }
        }
        if sh.stop.load(Ordering::Acquire) {
            return;
        }
        let gen = sh.seq.load(Ordering::Acquire);
        last = gen;
        if sh
            .claim
            .compare_exchange(gen - 1, gen, Ordering::AcqRel, Ordering::Relaxed)
            .is_err()
        {
            // The caller took this call over (or it is long gone).
            continue;
        }
        #[cfg(test)]
        while sh.stall.load(Ordering::SeqCst) {
            std::hint::spin_loop();
        }
        let t0 = Instant::now();
        // SAFETY: our claim of `gen` means the caller published it with `input` written and
        // writes `input` again only after `done` reaches `gen`; it reads `result` only after
        // that too (or never, for a call it stopped waiting for).
        let r = unsafe { sh.mvm.apply(&*sh.input.get(), &mut *sh.result.get()) };
        sh.last_ns
            .store(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
        sh.status
            .store(if r.is_ok() { OK } else { FAILED }, Ordering::Relaxed);
        sh.done.store(gen, Ordering::Release);
    }
}

impl Drop for MvmWorker {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            h.thread().unpark();
            let _ = h.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mvm::FactoredOptions;

    fn small() -> FactoredMvm {
        let (n_meas, n_act) = (200, 10);
        let a: Vec<f32> = (0..n_meas * n_act)
            .map(|i| {
                let (j, k) = (i / n_meas, i % n_meas);
                let d = (k as f32 - 20.0 * j as f32 - 10.0) / 6.0;
                (-0.5 * d * d).exp()
            })
            .collect();
        let ginv: Vec<f32> = (0..n_act * n_act)
            .map(|i| if i % (n_act + 1) == 0 { 0.5 } else { 0.01 })
            .collect();
        FactoredMvm::new(&a, n_meas, n_act, &ginv, None, FactoredOptions::default()).unwrap()
    }

    #[test]
    fn worker_gives_the_same_bits_and_overlaps() {
        let direct = small();
        let mut w = MvmWorker::new(small(), Duration::from_millis(1)).unwrap();
        let mut want = vec![0f32; 10];
        let mut got = vec![0f32; 10];
        for k in 0..200 {
            let s: Vec<f32> = (0..200).map(|i| ((i * 7 + k) % 13) as f32 * 0.1).collect();
            direct.apply(&s, &mut want).unwrap();
            let ran = w.apply_overlapped(&s, &mut got, || k * 2).unwrap();
            assert_eq!(ran, k * 2);
            assert_eq!(got, want, "call {k}");
            if k % 50 == 0 {
                // Let the worker park, then wake it.
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        // A parked worker is often overtaken by the caller: same bits either way.
        for k in 0..20 {
            std::thread::sleep(Duration::from_millis(2));
            let s: Vec<f32> = (0..200).map(|i| ((i * 3 + k) % 11) as f32 * 0.1).collect();
            direct.apply(&s, &mut want).unwrap();
            w.apply(&s, &mut got).unwrap();
            assert_eq!(got, want);
        }
        assert!(w.apply(&[0.0; 199], &mut got).is_err());
        assert!(w.apply(&[0.0; 200], &mut got[1..]).is_err());
        let mut bad = vec![0f32; 200];
        bad[3] = f32::NAN;
        assert!(w.apply(&bad, &mut got).is_err());
        w.apply(&[0.0; 200], &mut got).unwrap();
        assert!(got.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn a_stalled_worker_does_not_hold_up_the_caller() {
        let (tx, rx) = std::sync::mpsc::channel();
        let body = std::thread::spawn(move || {
            let direct = small();
            let mut w = MvmWorker::new(small(), Duration::from_millis(50)).unwrap();
            let sh = w.shared.clone();
            let input = |k: usize| -> Vec<f32> {
                (0..200).map(|i| ((i * 5 + k) % 9) as f32 * 0.1).collect()
            };
            let (mut want, mut got) = (vec![0f32; 10], vec![0f32; 10]);
            sh.stall.store(true, Ordering::SeqCst);
            // The work returns only once the worker has claimed the call, which it then holds.
            let gen = w.gen + 1;
            let s = input(0);
            direct.apply(&s, &mut want).unwrap();
            let claimed = || {
                while sh.claim.load(Ordering::SeqCst) != gen {
                    std::hint::spin_loop();
                }
            };
            w.apply_overlapped(&s, &mut got, claimed).unwrap();
            assert_eq!(got, want);
            assert_eq!(w.abandoned, Some(gen));
            // While the worker holds that call, calls run on the caller and publish nothing.
            for k in 1..6 {
                let s = input(k);
                direct.apply(&s, &mut want).unwrap();
                assert_eq!(w.apply_overlapped(&s, &mut got, || k).unwrap(), k);
                assert_eq!(got, want, "call {k}");
            }
            assert_eq!(w.gen, gen);
            sh.stall.store(false, Ordering::SeqCst);
            while sh.done.load(Ordering::SeqCst) != gen {
                std::hint::spin_loop();
            }
            // Then the worker takes calls again (the work waits for its claim).
            for k in 6..12 {
                let s = input(k);
                direct.apply(&s, &mut want).unwrap();
                let next = w.gen + 1;
                let claimed = || {
                    while sh.claim.load(Ordering::SeqCst) != next {
                        std::hint::spin_loop();
                    }
                };
                w.apply_overlapped(&s, &mut got, claimed).unwrap();
                assert_eq!(got, want, "call {k}");
            }
            assert_eq!(w.gen, gen + 6);
            assert!(w.abandoned.is_none());
            // The worker computed each of them (its result is what the caller returned).
            assert_eq!(sh.done.load(Ordering::SeqCst), gen + 6);
            tx.send(()).unwrap();
        });
        // A caller that waits for the stalled worker would never get here.
        let r = rx.recv_timeout(Duration::from_secs(20));
        if r.is_err() {
            panic!("the caller waited for the stalled worker");
        }
        body.join().unwrap();
    }

    #[test]
    fn helper_runs_every_block_once_on_both_threads() {
        let mut w = MvmWorker::new(small(), Duration::from_millis(50)).unwrap();
        let h = w.helper();
        let caller = std::thread::current().id();
        let s = vec![0.1f32; 200];
        let mut out = vec![0f32; 10];
        let mut on_worker = 0;
        for _ in 0..50 {
            // A call wakes the worker, which then spins (and helps) for up to 50 ms.
            w.apply(&s, &mut out).unwrap();
            let counts: Vec<AtomicUsize> = (0..24).map(|_| AtomicUsize::new(0)).collect();
            let others = AtomicUsize::new(0);
            h.run(counts.len(), &|b| {
                counts[b].fetch_add(1, Ordering::SeqCst);
                if std::thread::current().id() != caller {
                    others.fetch_add(1, Ordering::SeqCst);
                }
                let t = Instant::now();
                while t.elapsed() < Duration::from_micros(20) {
                    std::hint::spin_loop();
                }
            });
            for (b, c) in counts.iter().enumerate() {
                assert_eq!(c.load(Ordering::SeqCst), 1, "block {b}");
            }
            on_worker += others.load(Ordering::SeqCst);
        }
        assert!(on_worker > 0, "the spinning worker never took a block");
        h.run(0, &|_| panic!("no blocks"));
        // Without the worker the caller runs every block itself.
        drop(w);
        let counts: Vec<AtomicUsize> = (0..10).map(|_| AtomicUsize::new(0)).collect();
        h.run(counts.len(), &|b| {
            assert_eq!(std::thread::current().id(), caller);
            counts[b].fetch_add(1, Ordering::SeqCst);
        });
        assert!(counts.iter().all(|c| c.load(Ordering::SeqCst) == 1));
    }
}
