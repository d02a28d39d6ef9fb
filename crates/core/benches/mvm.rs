//! Latency of the batch-1 MVM `c = R s` at paper scale (848 x 6456), random R; and of the
//! factored form `G^-1 (A^T s)` ([`FactoredMvm`](nlwfs_core::mvm::FactoredMvm)) with the paper
//! simulator's own interaction matrix (its sparsity is what matters; calibrated at start-up).
//!
//! Run: `cargo bench -p nlwfs-core --bench mvm`
//! Besides criterion's estimates, prints per-call p50 / p99 over 5000 timed calls per variant.
//!
//! Group `stream_read` (`cargo bench -p nlwfs-core --bench mvm -- stream_read`): the bandwidth
//! floor of those calls, a plain read of buffers of the MVM's weight sizes (22 / 11 / 5.5 MB,
//! and a ~1 MB L2-resident reference), repeated passes over the same buffer on 1 thread and
//! shared by 2 threads (the caller and one persistent worker, claiming blocks from either end
//! as `FastMvm` does); prints the p50 / p99 time per pass and GB/s. With
//! `NLWFS_STREAM_JSON=path` the numbers are also written there as JSON (read by
//! `benchmarks/mvm_apply.py --stream-json`). A filter only selects criterion's benchmarks: the
//! p50 / p99 printouts of both groups run every time.

mod imp {
    use criterion::{Criterion, Throughput};
    use nlwfs_core::mvm::{
        simulator_interaction_matrix, y_column_major_order, BlockClaims, FactoredOptions, FastMvm,
        FastMvmOptions, Mvm, Precision, Tier,
    };
    use nlwfs_core::{SimConfig, Simulator};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::hint::black_box;
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
    use std::time::{Duration, Instant};

    const N_ACT: usize = 848;
    const N_MEAS: usize = 6456;

    fn data() -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let r = (0..N_ACT * N_MEAS)
            .map(|_| rng.random::<f32>() * 0.02 - 0.01)
            .collect();
        let s = (0..N_MEAS)
            .map(|_| rng.random::<f32>() * 0.2 - 0.1)
            .collect();
        (r, s)
    }

    fn percentiles(f: impl FnMut()) -> (f64, f64) {
        percentiles_n(500, 5000, f)
    }

    /// p50 / p99 (us) of `calls` timed calls after `warmup` untimed ones.
    fn percentiles_n(warmup: usize, calls: usize, mut f: impl FnMut()) -> (f64, f64) {
        for _ in 0..warmup {
            f();
        }
        let mut t: Vec<f64> = (0..calls)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.total_cmp(b));
        (t[t.len() / 2], t[t.len() * 99 / 100])
    }

    pub fn bench_mvm(c: &mut Criterion) {
        eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
        let (r, s) = data();
        let mut out = vec![0.0f32; N_ACT];
        let mut g = c.benchmark_group("mvm_848x6456");
        g.warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(2))
            .sample_size(50);
        let mut summary = Vec::new();

        // Baseline: faer's GEMV on the same fp32 matrix.
        let rm = faer::MatRef::from_row_major_slice(&r, N_ACT, N_MEAS);
        let sm = faer::MatRef::from_column_major_slice(&s, N_MEAS, 1);
        let mut om = faer::Mat::<f32>::zeros(N_ACT, 1);
        for (name, par) in [
            ("faer_f32_seq", faer::Par::Seq),
            ("faer_f32_rayon2", faer::Par::rayon(2)),
        ] {
            let mut run = || {
                faer::linalg::matmul::matmul(
                    om.as_mut(),
                    faer::Accum::Replace,
                    rm,
                    black_box(sm),
                    1.0,
                    par,
                )
            };
            g.bench_function(name, |b| b.iter(&mut run));
            summary.push((name.to_string(), percentiles(&mut run)));
        }

        let best = Tier::detect();
        let mut variants = vec![];
        for p in [Precision::F32, Precision::I16, Precision::I8] {
            for threads in [1, 2] {
                variants.push((p, threads, best, true));
                // Same, with a fixed pass direction (no L2 reuse from call to call).
                variants.push((p, threads, best, false));
            }
        }
        if best != Tier::Avx2 && Tier::Avx2.available() {
            for p in [Precision::F32, Precision::I16, Precision::I8] {
                variants.push((p, 1, Tier::Avx2, true));
            }
        }
        for (p, threads, isa, alternate) in variants {
            let opts = FastMvmOptions {
                precision: p,
                threads,
                isa: Some(isa),
                alternate,
                ..FastMvmOptions::default()
            };
            let m = FastMvm::new(&r, N_ACT, N_MEAS, opts).expect("applier");
            let dir = if alternate { "" } else { "_fixeddir" };
            let name = format!("{p:?}_{isa:?}_{threads}t{dir}");
            let mut run = || m.apply(black_box(&s), black_box(&mut out)).expect("apply");
            g.bench_function(&name, |b| b.iter(&mut run));
            let pct = percentiles(&mut run);
            let share = if threads == 2 {
                format!(", worker share {:.2}", m.worker_share())
            } else {
                String::new()
            };
            summary.push((
                format!("{name} ({:.1} MB{share})", m.weight_bytes() as f64 / 1e6),
                pct,
            ));
        }
        // The factored form, on the paper simulator's interaction matrix (alpha 0.55).
        let sim = Simulator::new(&SimConfig::default()).expect("simulator");
        let a = simulator_interaction_matrix(&sim, 0.3).expect("interaction matrix");
        let mvm = Mvm::with_alpha(a, 0.55).expect("mvm");
        let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).expect("order");
        let fact = mvm
            .factored(Some(&order), FactoredOptions::default())
            .expect("factored");
        let name = format!(
            "Factored_{:?}_1t ({:.1} % of A)",
            fact.isa(),
            100.0 * fact.stored_fraction()
        );
        let mut run = || {
            fact.apply(black_box(&s), black_box(&mut out))
                .expect("apply")
        };
        g.bench_function("Factored_1t", |b| b.iter(&mut run));
        summary.push((
            format!("{name} ({:.1} MB)", fact.weight_bytes() as f64 / 1e6),
            percentiles(&mut run),
        ));
        g.finish();
        println!("\nper-call latency over 5000 calls (us):");
        for (name, (p50, p99)) in summary {
            println!("  {name:58} p50 {p50:8.1}   p99 {p99:8.1}");
        }
    }

    // --------------------------------------------------------------------------------------
    // stream_read: the bandwidth floor of the calls above (a plain read of the same bytes).
    // --------------------------------------------------------------------------------------

    /// One 64-byte line; a `Vec<Line>` is 64-byte aligned, like the MVM's weight storage.
    #[repr(C, align(64))]
    #[derive(Clone, Copy)]
    struct Line([u64; 8]);

    /// Buffers as `(label, lines per row, rows)`: the three `FastMvm` storages at 848 x 6456
    /// (rows padded to 6464 elements, 64-byte aligned; 21.9 / 11.0 / 5.5 MB, the bytes
    /// `FastMvm::weight_bytes` counts) and a 1.0 MB reference (162 int8 rows) that stays in
    /// one core's 2 MiB L2.
    fn stream_sizes() -> Vec<(&'static str, usize, usize)> {
        let row = N_MEAS.div_ceil(64); // lines per padded row of int8
        vec![
            ("fp32", 4 * row, N_ACT),
            ("int16", 2 * row, N_ACT),
            ("int8", row, N_ACT),
            ("l2ref", row, (1 << 20) / (64 * row)),
        ]
    }

    /// `bytes` (rounded up to whole lines) of pseudo-random words. Every page is written, so
    /// no part of the buffer is the kernel's shared zero page.
    fn stream_buffer(bytes: usize) -> Vec<Line> {
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        (0..bytes.div_ceil(64))
            .map(|_| {
                let mut l = Line([0; 8]);
                for w in &mut l.0 {
                    x ^= x << 13; // xorshift64
                    x ^= x >> 7;
                    x ^= x << 17;
                    *w = x;
                }
                l
            })
            .collect()
    }

    #[derive(Debug, Clone, Copy, PartialEq)]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    enum ReadIsa {
        Avx512,
        Avx2,
        Portable,
    }

    impl ReadIsa {
        fn detect() -> Self {
            match nlwfs_core::cpu::tier() {
                t if t >= Tier::Avx512 => ReadIsa::Avx512,
                Tier::Avx2 => ReadIsa::Avx2,
                _ => ReadIsa::Portable,
            }
        }
    }

    /// Wrapping sum of the 32-bit lanes of `lines` (whole rows of `rl` lines). The value is
    /// meaningless; it only keeps every load alive (the callers `black_box` it).
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    fn read_rows(isa: ReadIsa, lines: &[Line], rl: usize) -> u32 {
        match isa {
            // SAFETY: `ReadIsa::detect` checked the CPU feature.
            #[cfg(target_arch = "x86_64")]
            ReadIsa::Avx512 => unsafe { read_avx512(lines, rl) },
            // SAFETY: as above.
            #[cfg(target_arch = "x86_64")]
            ReadIsa::Avx2 => unsafe { read_avx2(lines) },
            _ => read_portable(lines),
        }
    }

    fn read_portable(lines: &[Line]) -> u32 {
        let mut acc = [0u64; 8];
        for l in lines {
            for k in 0..8 {
                acc[k] = acc[k].wrapping_add(l.0[k]);
            }
        }
        let s = acc.iter().fold(0u64, |a, &b| a.wrapping_add(b));
        (s ^ (s >> 32)) as u32
    }

    /// The access pattern of the MVM's AVX-512 float kernel: four rows at a time, two aligned
    /// 64-byte loads per row per step (four concurrent streams one row apart), eight zmm
    /// accumulators; rows past a multiple of four are read one by one.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn read_avx512(lines: &[Line], rl: usize) -> u32 {
        use std::arch::x86_64::*;
        debug_assert!(rl > 0 && lines.len().is_multiple_of(rl));
        let nr = lines.len() / rl;
        let p = lines.as_ptr() as *const __m512i;
        // SAFETY (every use): the index is < nr * rl = lines.len(); lines are 64-byte aligned.
        macro_rules! ld {
            ($i:expr) => {
                unsafe { _mm512_load_si512(p.add($i) as *const _) }
            };
        }
        let z = _mm512_setzero_si512();
        let mut a = [z; 8];
        let mut r = 0;
        while r + 4 <= nr {
            let (p0, p1, p2, p3) = (r * rl, (r + 1) * rl, (r + 2) * rl, (r + 3) * rl);
            let mut c = 0;
            while c + 2 <= rl {
                a[0] = _mm512_add_epi32(a[0], ld!(p0 + c));
                a[1] = _mm512_add_epi32(a[1], ld!(p0 + c + 1));
                a[2] = _mm512_add_epi32(a[2], ld!(p1 + c));
                a[3] = _mm512_add_epi32(a[3], ld!(p1 + c + 1));
                a[4] = _mm512_add_epi32(a[4], ld!(p2 + c));
                a[5] = _mm512_add_epi32(a[5], ld!(p2 + c + 1));
                a[6] = _mm512_add_epi32(a[6], ld!(p3 + c));
                a[7] = _mm512_add_epi32(a[7], ld!(p3 + c + 1));
                c += 2;
            }
            if c < rl {
                a[0] = _mm512_add_epi32(a[0], ld!(p0 + c));
                a[2] = _mm512_add_epi32(a[2], ld!(p1 + c));
                a[4] = _mm512_add_epi32(a[4], ld!(p2 + c));
                a[6] = _mm512_add_epi32(a[6], ld!(p3 + c));
            }
            r += 4;
        }
        for i in r * rl..nr * rl {
            a[0] = _mm512_add_epi32(a[0], ld!(i));
        }
        let mut t = a[0];
        for v in &a[1..] {
            t = _mm512_add_epi32(t, *v);
        }
        _mm512_reduce_add_epi32(t) as u32
    }

    /// Four independent ymm accumulators, two aligned 32-byte loads per line.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn read_avx2(lines: &[Line]) -> u32 {
        use std::arch::x86_64::*;
        let n = 2 * lines.len(); // 32-byte halves
        let p = lines.as_ptr() as *const __m256i;
        let (mut a0, mut a1, mut a2, mut a3) = (
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
        );
        let mut i = 0;
        while i + 4 <= n {
            // SAFETY: i + 3 < n; every half line is 32-byte aligned.
            unsafe {
                a0 = _mm256_add_epi32(a0, _mm256_load_si256(p.add(i)));
                a1 = _mm256_add_epi32(a1, _mm256_load_si256(p.add(i + 1)));
                a2 = _mm256_add_epi32(a2, _mm256_load_si256(p.add(i + 2)));
                a3 = _mm256_add_epi32(a3, _mm256_load_si256(p.add(i + 3)));
            }
            i += 4;
        }
        if i < n {
            // SAFETY: n is even, so i + 1 < n.
            unsafe {
                a0 = _mm256_add_epi32(a0, _mm256_load_si256(p.add(i)));
                a1 = _mm256_add_epi32(a1, _mm256_load_si256(p.add(i + 1)));
            }
        }
        let s = _mm256_add_epi32(_mm256_add_epi32(a0, a1), _mm256_add_epi32(a2, a3));
        let mut lanes = [0u32; 8];
        // SAFETY: 32 bytes into a [u32; 8].
        unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, s) };
        lanes.iter().fold(0u32, |a, &b| a.wrapping_add(b))
    }

    /// Rows per block of work sharing (the MVM's `BLK`): 53 blocks at 848 rows.
    const STREAM_BLK: usize = 16;

    /// The work sharing of `FastMvm` (mvm/kernels.rs, `Inner`), reduced to plain reads: the
    /// blocks of one pass are claimed by the caller from the front and by one persistent
    /// worker from the back through one packed atomic word (generation, front, back), so a
    /// worker that is slow to wake up or descheduled on a busy machine only means that the
    /// caller reads more blocks. With `alternate`, odd passes map logical block `k` to
    /// physical block `(m - 1 - k) mod nb`, `m` being the blocks the caller took in the last
    /// even pass: each thread starts where it ended, on the lines still in its L2.
    struct Stream<'a> {
        buf: &'a [Line],
        isa: ReadIsa,
        /// Lines per row, rows, blocks.
        rl: usize,
        rows: usize,
        nb: usize,
        alternate: bool,
        /// Generation of the current pass (written by the caller only).
        seq: AtomicU64,
        claims: BlockClaims,
        /// Blocks finished by the worker in the current pass.
        worker_done: AtomicUsize,
        job_odd: AtomicBool,
        job_m: AtomicUsize,
        stop: AtomicBool,
    }

    /// The caller's side of a [`Stream`].
    struct Caller<'a, 'b> {
        s: &'b Stream<'a>,
        two: bool,
        gen: u64,
        meet: usize,
        worker_blocks: u64,
        blocks: u64,
    }

    impl<'a> Stream<'a> {
        fn new(buf: &'a [Line], rl: usize, isa: ReadIsa, alternate: bool) -> Self {
            let rows = buf.len() / rl;
            assert!(rows * rl == buf.len() && rows > 0);
            let nb = rows.div_ceil(STREAM_BLK);
            Stream {
                buf,
                isa,
                rl,
                rows,
                nb,
                alternate,
                seq: AtomicU64::new(0),
                claims: BlockClaims::default(),
                worker_done: AtomicUsize::new(0),
                job_odd: AtomicBool::new(false),
                job_m: AtomicUsize::new(nb),
                stop: AtomicBool::new(false),
            }
        }

        fn block(&self, k: usize, odd: bool, m: usize) {
            let nb = self.nb;
            let p = if odd { (m + nb - 1 - k) % nb } else { k };
            let r0 = p * STREAM_BLK;
            let r1 = (r0 + STREAM_BLK).min(self.rows);
            let lines = black_box(&self.buf[r0 * self.rl..r1 * self.rl]);
            black_box(read_rows(self.isa, lines, self.rl));
        }

        /// The worker thread: spins for the next pass (giving the core away every 4096
        /// spins, as the MVM's worker does), sleeps in 50 us steps after 2 ms without work.
        fn worker(&self) {
            let mut last = 0u64;
            let mut spins = 0u32;
            let mut idle = Instant::now();
            loop {
                let s = self.seq.load(Ordering::Acquire);
                if s != last {
                    last = s;
                    let odd = self.job_odd.load(Ordering::Relaxed);
                    let m = self.job_m.load(Ordering::Relaxed);
                    while let Some(k) = self.claims.claim(s, false) {
                        self.block(k, odd, m);
                        self.worker_done.fetch_add(1, Ordering::Release);
                    }
                    idle = Instant::now();
                } else if self.stop.load(Ordering::Acquire) {
                    return;
                } else {
                    std::hint::spin_loop();
                    spins = spins.wrapping_add(1);
                    if spins.is_multiple_of(4096) {
                        std::thread::yield_now();
                    }
                    if spins.is_multiple_of(256) && idle.elapsed() > Duration::from_millis(2) {
                        std::thread::sleep(Duration::from_micros(50));
                    }
                }
            }
        }
    }

    impl Caller<'_, '_> {
        /// One pass over the whole buffer; returns when every block has been read.
        fn pass(&mut self) {
            let s = self.s;
            let nb = s.nb;
            self.gen += 1;
            let gen = self.gen;
            let odd = s.alternate && gen % 2 == 1;
            let m = if self.two { self.meet } else { nb };
            if self.two {
                s.worker_done.store(0, Ordering::Relaxed);
                s.job_odd.store(odd, Ordering::Relaxed);
                s.job_m.store(m, Ordering::Relaxed);
            }
            s.claims.open(gen, nb);
            if self.two {
                s.seq.store(gen, Ordering::SeqCst);
            }
            let mut mine = 0;
            while let Some(k) = s.claims.claim(gen, true) {
                s.block(k, odd, m);
                mine += 1;
            }
            if !odd {
                self.meet = mine.clamp(1, nb);
            }
            if self.two {
                let claimed = s.claims.close(gen, s.nb);
                while s.worker_done.load(Ordering::Acquire) < claimed {
                    std::hint::spin_loop();
                }
                self.worker_blocks += claimed as u64;
            }
            self.blocks += nb as u64;
        }
    }

    /// Stops the worker on every exit path of the measuring thread, so the scope can join it.
    struct StopOnDrop<'a, 'b>(&'b Stream<'a>);

    impl Drop for StopOnDrop<'_, '_> {
        fn drop(&mut self) {
            self.0.stop.store(true, Ordering::Release);
        }
    }

    struct StreamRow {
        name: String,
        label: &'static str,
        bytes: usize,
        threads: usize,
        alternate: bool,
        passes: usize,
        p50: f64,
        p99: f64,
        worker_share: Option<f64>,
    }

    /// Time per pass over buffers of the MVM's weight sizes: the steady state of repeated
    /// passes over one buffer (criterion, then p50 / p99 of single passes), on 1 thread and
    /// on 2 (the caller and a persistent worker sharing the blocks of each pass as `FastMvm`
    /// shares its rows). `_alt`: the block order alternates from pass to pass as in the MVM's
    /// default; without it every pass runs front to back (the plain streaming floor, with no
    /// reuse of L2 contents between passes).
    pub fn bench_stream_read(c: &mut Criterion) {
        let isa = ReadIsa::detect();
        let mut g = c.benchmark_group("stream_read");
        g.warm_up_time(Duration::from_millis(300))
            .measurement_time(Duration::from_secs(1))
            .sample_size(20);
        let mut rows = Vec::new();
        for (label, rl, n_rows) in stream_sizes() {
            let buf = stream_buffer(rl * n_rows * 64);
            let bytes = buf.len() * 64;
            g.throughput(Throughput::Bytes(bytes as u64));
            // About 8 GB read per variant for the percentiles, 1000 .. 5000 passes.
            let passes = (8e9 / bytes as f64).clamp(1000.0, 5000.0) as usize;
            for threads in [1, 2] {
                for alternate in [false, true] {
                    let dir = if alternate { "_alt" } else { "" };
                    let name = format!("{label}_{:.1}MB_{threads}t{dir}", bytes as f64 / 1e6);
                    let stream = Stream::new(&buf, rl, isa, alternate);
                    let two = threads == 2;
                    let ((p50, p99), share) = std::thread::scope(|sc| {
                        let st = &stream;
                        if two {
                            sc.spawn(move || st.worker());
                        }
                        let _stop = StopOnDrop(st);
                        let mut caller = Caller {
                            s: st,
                            two,
                            gen: 0,
                            meet: st.nb.div_ceil(2),
                            worker_blocks: 0,
                            blocks: 0,
                        };
                        g.bench_function(&name, |b| b.iter(|| caller.pass()));
                        // The worker share printed is that of the timed passes below.
                        caller.worker_blocks = 0;
                        caller.blocks = 0;
                        let pct = percentiles_n(50, passes, || caller.pass());
                        let share = caller.worker_blocks as f64 / caller.blocks.max(1) as f64;
                        (pct, two.then_some(share))
                    });
                    rows.push(StreamRow {
                        name,
                        label,
                        bytes,
                        threads,
                        alternate,
                        passes,
                        p50,
                        p99,
                        worker_share: share,
                    });
                }
            }
        }
        g.finish();

        println!(
            "\nstream read ({isa:?} loads), time per pass over the buffer (us), GB/s at p50, \
             1000-5000 passes per variant:"
        );
        for r in &rows {
            let share = r
                .worker_share
                .map(|w| format!(", worker share {w:.2}"))
                .unwrap_or_default();
            println!(
                "  {:58} p50 {:8.1}   p99 {:8.1}   {:6.1} GB/s",
                format!("{}{share}", r.name),
                r.p50,
                r.p99,
                r.bytes as f64 / r.p50 / 1e3
            );
        }
        if let Ok(path) = std::env::var("NLWFS_STREAM_JSON") {
            let results: Vec<serde_json::Value> = rows
                .iter()
                .map(|r| {
                    serde_json::json!({
                        "name": r.name,
                        "label": r.label,
                        "bytes": r.bytes,
                        "threads": r.threads,
                        "alternate": r.alternate,
                        "passes": r.passes,
                        "p50_us": r.p50,
                        "p99_us": r.p99,
                        "gb_per_s_p50": r.bytes as f64 / r.p50 / 1e3,
                        "worker_share": r.worker_share,
                    })
                })
                .collect();
            let doc = serde_json::json!({
                "benchmark": "stream_read",
                "source": "crates/core/benches/mvm.rs",
                "isa": format!("{isa:?}"),
                "rows_per_block": STREAM_BLK,
                "loadavg_end": std::fs::read_to_string("/proc/loadavg")
                    .map(|s| s.trim().to_string())
                    .ok(),
                "results": results,
            });
            let text = serde_json::to_string_pretty(&doc).expect("json");
            match std::fs::write(&path, text) {
                Ok(()) => println!("wrote {path}"),
                Err(e) => eprintln!("cannot write {path}: {e}"),
            }
        }
    }

    criterion::criterion_group!(benches, bench_mvm, bench_stream_read);
}

criterion::criterion_main!(imp::benches);
