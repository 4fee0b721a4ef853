//! Data-parallel training: the TCP ring all-reduce between threads over loopback (against an
//! f64 sum, bit-identical on every rank and from run to run; dead, silent and out-of-step peers
//! fail with their names instead of hanging), and `dimer train` in two processes against one.
mod common;

use common::{tmp_dir, Rng};
use dimer::train::collective::{Collective, Rendezvous, TcpRing, PIECE};
use dimer::train::parallel::DataParallel;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Runs `f(rank, ring)` on `world` threads joined in one ring over loopback (rank 0 on a free
/// port) and returns what each rank returned, in rank order.
fn on_ring<T: Send>(world: usize, timeout: Duration, f: impl Fn(usize, TcpRing) -> T + Sync) -> Vec<T> {
    let rdv = Rendezvous::bind("127.0.0.1:0").unwrap();
    let addr = rdv.local_addr().unwrap().to_string();
    std::thread::scope(|s| {
        let f = &f;
        let addr = &addr;
        let zero = s.spawn(move || f(0, rdv.ring(world, timeout).unwrap()));
        let others: Vec<_> =
            (1..world).map(|r| s.spawn(move || f(r, TcpRing::connect(r, world, addr, timeout).unwrap()))).collect();
        let mut out = vec![zero.join().unwrap()];
        out.extend(others.into_iter().map(|h| h.join().unwrap()));
        out
    })
}

/// Rank `rank`'s test vector of `n` values: mixed signs and magnitudes over six decades, so
/// that the order of the sums shows in the rounding.
fn values(rank: usize, n: usize) -> Vec<f32> {
    let mut rng = Rng::new(1000 + rank as u64 * 7919 + n as u64);
    (0..n).map(|_| (rng.range(-1.0, 1.0) * 10f64.powf(rng.range(-3.0, 3.0))) as f32).collect()
}

const SIZES: [usize; 8] = [0, 1, 2, 7, 1000, 100_003, 2 * PIECE + 5, 600_011];

/// For world 1, 2 and 3 and sizes from 0 to several ring pieces per segment (fewer elements
/// than ranks included): every rank gets bit-for-bit the same vector, a second ring gets the
/// same bits again, and each element is within the rounding bound of W−1 f32 additions,
/// (W−1)·2⁻²⁴·Σ|x|, of the sum in f64.
#[test]
fn ring_all_reduce_is_the_sum_bit_identical_on_every_rank() {
    for world in 1..=3 {
        let run = || {
            on_ring(world, Duration::from_secs(30), |rank, mut ring| {
                assert_eq!((ring.rank(), ring.world()), (rank, world));
                SIZES
                    .iter()
                    .map(|&n| {
                        let mut v = values(rank, n);
                        ring.all_reduce_sum(&mut v).unwrap();
                        v
                    })
                    .collect::<Vec<_>>()
            })
        };
        let (first, second) = (run(), run());
        for (i, &n) in SIZES.iter().enumerate() {
            let inputs: Vec<Vec<f32>> = (0..world).map(|r| values(r, n)).collect();
            for rank in 0..world {
                let (a, b) = (&first[0][i], &first[rank][i]);
                assert!(
                    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "world {world}, n {n}: rank {rank} differs from rank 0"
                );
                let c = &second[rank][i];
                assert!(
                    b.iter().zip(c).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "world {world}, n {n}: rank {rank} differs between runs"
                );
            }
            let mut worst = 0.0f64;
            for (j, got) in first[0][i].iter().enumerate() {
                let exact: f64 = inputs.iter().map(|v| v[j] as f64).sum();
                let mag: f64 = inputs.iter().map(|v| (v[j] as f64).abs()).sum();
                let bound = (world - 1) as f64 * mag * 2f64.powi(-24);
                let err = (*got as f64 - exact).abs();
                assert!(
                    err <= bound,
                    "world {world}, n {n}, element {j}: {got} vs {exact} (error {err:e}, bound {bound:e})"
                );
                worst = worst.max(err / mag.max(f64::MIN_POSITIVE));
            }
            eprintln!("world {world}, n {n}: worst relative error {worst:.2e}");
        }
    }
}

/// Rank 0's bytes reach every rank.
#[test]
fn broadcast_gives_every_rank_rank_zeros_bytes() {
    let want: Vec<u8> = (0..100_000u32).map(|i| (i * 31 % 251) as u8).collect();
    let got = on_ring(3, Duration::from_secs(30), |rank, mut ring| {
        let mut b = if rank == 0 { want.clone() } else { vec![7; 3] };
        ring.broadcast(&mut b).unwrap();
        b
    });
    assert!(got.iter().all(|b| *b == want));
}

/// A rank that exits (its ring dropped) fails the others at once, not after their timeout, with
/// an error naming a peer; the broken ring then refuses every later call immediately.
#[test]
fn a_rank_that_exits_fails_the_others_at_once() {
    let timeout = Duration::from_secs(30);
    let t0 = Instant::now();
    let errs = on_ring(3, timeout, |rank, mut ring| {
        if rank == 2 {
            drop(ring);
            return None;
        }
        let mut v = values(rank, 100_003);
        let e = ring.all_reduce_sum(&mut v).expect_err("rank 2 is gone").to_string();
        let again = ring.all_reduce_sum(&mut v).expect_err("the ring is broken").to_string();
        Some((e, again))
    });
    let took = t0.elapsed();
    for (rank, e) in errs.iter().enumerate().take(2) {
        let (e, again) = e.as_ref().unwrap();
        eprintln!("rank {rank}: {e}\n        then: {again}");
        assert!(e.contains(&format!("rank {rank}:")) && e.contains("rank "), "{e}");
        assert!(again.contains("broke earlier"), "{again}");
    }
    assert!(errs[0].as_ref().unwrap().0.contains("rank 2"), "rank 0 receives from rank 2: {:?}", errs[0]);
    assert!(took < Duration::from_secs(10), "took {took:?}: the failure waited for a timeout");
}

/// A rank that stays connected but never takes part fails its peer after the timeout, with
/// the peer's name and the time waited.
#[test]
fn a_silent_rank_times_out_with_its_name() {
    let errs = on_ring(2, Duration::from_secs(1), |rank, mut ring| {
        if rank == 1 {
            std::thread::sleep(Duration::from_secs(3));
            return None;
        }
        let t0 = Instant::now();
        let e = ring.all_reduce_sum(&mut [1.0; 64]).expect_err("rank 1 is silent").to_string();
        Some((e, t0.elapsed()))
    });
    let (e, took) = errs[0].clone().unwrap();
    eprintln!("{e} (after {took:?})");
    assert!(e.contains("no data from rank 1") && e.contains("for 1 s"), "{e}");
    assert!(took >= Duration::from_millis(900) && took < Duration::from_millis(2900), "{took:?}");
}

/// Ranks that reduce vectors of different lengths fail (a message of the wrong size is an
/// error with both sizes, never a silent misaligned sum).
#[test]
fn ranks_out_of_step_fail_with_what_they_got() {
    let errs = on_ring(2, Duration::from_secs(30), |rank, mut ring| {
        let mut v = vec![1.0f32; 10 + 2 * rank];
        ring.all_reduce_sum(&mut v).expect_err("lengths differ").to_string()
    });
    eprintln!("{errs:#?}");
    assert!(errs.iter().any(|e| e.contains("bytes where") && e.contains("expected")), "{errs:?}");
    // A broadcast against an all-reduce: the kinds differ.
    let errs = on_ring(2, Duration::from_secs(30), |rank, mut ring| {
        if rank == 0 {
            ring.broadcast(&mut vec![1, 2, 3]).and(ring.all_reduce_sum(&mut [0.0; 4])).err().map(|e| e.to_string())
        } else {
            ring.all_reduce_sum(&mut [0.0; 4]).err().map(|e| e.to_string())
        }
    });
    eprintln!("{errs:#?}");
    assert!(
        errs[1]
            .as_deref()
            .is_some_and(|e| e.contains("a `broadcast` message where `all-reduce (reduce-scatter)` was expected")),
        "{errs:?}"
    );
}

/// The rendezvous refuses a rank started with another world size and a rank that joins twice;
/// every rank that joined hears why.
#[test]
fn rendezvous_refuses_a_world_that_cannot_form() {
    let t = Duration::from_secs(20);
    for case in ["other world", "twice"] {
        let rdv = Rendezvous::bind("127.0.0.1:0").unwrap();
        let addr = rdv.local_addr().unwrap().to_string();
        let (zero, others) = std::thread::scope(|s| {
            let zero = s.spawn(move || rdv.ring(3, t).err().expect("refused").to_string());
            let joiners: Vec<(usize, usize)> = match case {
                "other world" => vec![(1, 3), (2, 4)],
                _ => vec![(1, 3), (1, 3)],
            };
            let hs: Vec<_> = joiners
                .into_iter()
                .enumerate()
                .map(|(i, (rank, world))| {
                    let addr = addr.clone();
                    s.spawn(move || {
                        // The second joiner comes a little later, so rank 0 sees them in order.
                        std::thread::sleep(Duration::from_millis(200 * i as u64));
                        TcpRing::connect(rank, world, &addr, t).err().map(|e| e.to_string())
                    })
                })
                .collect();
            (zero.join().unwrap(), hs.into_iter().map(|h| h.join().unwrap()).collect::<Vec<_>>())
        });
        eprintln!("{case}: rank 0: {zero}\n  others: {others:?}");
        let want = if case == "other world" { "world 4" } else { "joined twice" };
        assert!(zero.contains("refused") && zero.contains(want), "{zero}");
        for e in &others {
            let e = e.as_deref().expect("a refused rank gets an error");
            assert!(e.contains("refused the run") && e.contains(want), "{e}");
        }
    }
}

/// `DataParallel::agree` fails every rank when one differs: that rank says where, the others
/// how many differ; gradient means are the same on every rank.
#[test]
fn ranks_agree_or_all_fail() {
    let errs = on_ring(3, Duration::from_secs(30), |rank, ring| {
        let mut p = DataParallel::new(Box::new(ring));
        p.agree("settings", "a\nb\nc").unwrap();
        let text = if rank == 1 { "a\nB\nc" } else { "a\nb\nc" };
        let e = p.agree("settings", text).expect_err("rank 1 differs").to_string();
        let m = p.mean([rank as f32, 1.0]).unwrap();
        (e, m)
    });
    eprintln!("{errs:#?}");
    assert!(errs[1].0.contains("settings differs from rank 0's at line 2: here `B`, rank 0 `b`"), "{}", errs[1].0);
    assert!(errs[0].0.contains("1 rank(s) have another settings"), "{}", errs[0].0);
    assert!(errs.iter().all(|(_, m)| *m == [1.0, 1.0]), "{errs:?}");
}

/// A free loopback port (bound and released; the OS does not hand it out again at once).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `dimer train` on `data` into `run` for `steps` steps of `batch` objects per rank.
fn train(data: &Path, run: &Path, steps: u32, batch: usize) -> Command {
    let mut c = common::dimer();
    c.args(["train", "--data", data.to_str().unwrap(), "--out", run.to_str().unwrap()])
        .args(["--steps", &steps.to_string(), "--batch", &batch.to_string(), "--checkpoint-every", "2"])
        .args(["--eik-points", "500", "--lr", "1e-3", "--warmup", "2", "--views", "3"])
        .args(["--sup-views", "2", "--sup-res", "32", "--lpips", "alex"]);
    c
}

/// Rank `rank` of 2 (TCP ring on loopback `port`).
fn rank_of_two(mut c: Command, rank: usize, port: u16) -> Command {
    c.args(["--world", "2", "--rank", &rank.to_string(), "--rendezvous", &format!("127.0.0.1:{port}")]).args([
        "--collective",
        "tcp",
        "--collective-timeout",
        "120",
    ]);
    c
}

fn finish(c: Child, who: &str) -> String {
    let out = c.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{who} failed:\n{err}");
    err
}

#[derive(serde::Deserialize, Debug)]
struct Step {
    step: u32,
    loss: f32,
    l_sdf: f32,
    l_eik: f32,
    grad_norm: f32,
    lr: f32,
}

fn steps_of(run: &Path) -> Vec<Step> {
    common::log_of(run).iter().map(|l| serde_json::from_str(l).unwrap()).collect()
}

type Host = std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>;

fn model_of(run: &Path) -> Host {
    dimer::model::safetensors::read_f32(&run.join("model.safetensors")).unwrap().into_iter().collect()
}

/// 2 processes × batch 2 take the steps of 1 process × batch 4: the same draws (rank r takes
/// draws 2r, 2r+1 of each step's 4) and eikonal points, gradients averaged before clipping. Only
/// the order of the gradient sums differs ((g0+g1)+(g2+g3) against ((g0+g1)+g2)+g3), so
/// the comparison has tolerances:
/// - the logged losses within 1e-5 relative (a few f32 roundings per step; seen: ≤ 1e-6), the
///   gradient norms within 1e-4 (they follow the weights, which differ from step 2 on as below;
///   seen: 2e-5 at step 4);
/// - the weights within 1e-2 of the distance they travelled from the initial weights (L2):
///   AdamW divides each element's step by that element's own gradient size, so an element whose
///   gradient is a near-cancelling sum turns an ulp into a visible step difference. Seen: 2e-3;
///   a run on other draws (batch 2 instead of 4) is 0.6 away.
///
/// Rank 1, pointed at a folder of its own, writes nothing.
#[test]
fn two_processes_with_batch_b_take_the_steps_of_one_with_batch_2b() {
    let tmp = tmp_dir("train-parallel");
    let data = common::tiny_dataset(&tmp, 4);
    let (one, two, two_r1) = (tmp.join("one"), tmp.join("two"), tmp.join("two-rank1"));
    let t0 = Instant::now();
    let r = train(&data, &one, 3, 4).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let t_one = t0.elapsed();
    let port = free_port();
    let t0 = Instant::now();
    let r1 = rank_of_two(train(&data, &two_r1, 3, 2), 1, port).stderr(Stdio::piped()).spawn().unwrap();
    let r0 = rank_of_two(train(&data, &two, 3, 2), 0, port).stderr(Stdio::piped()).spawn().unwrap();
    let (e0, e1) = (finish(r0, "rank 0"), finish(r1, "rank 1"));
    eprintln!("1 process × batch 4: {t_one:?}; 2 processes × batch 2: {:?}\n{e0}{e1}", t0.elapsed());
    assert!(!two_r1.exists(), "rank 1 wrote {}", two_r1.display());
    assert!(two.join("loss.png").is_file() && two.join("latest").is_file());
    let (a, b) = (steps_of(&one), steps_of(&two));
    assert_eq!(a.len(), 3);
    assert_eq!(b.len(), 3);
    let close = |x: f32, y: f32, tol: f32| (x - y).abs() <= tol * x.abs().max(y.abs());
    for (x, y) in a.iter().zip(&b) {
        eprintln!("{x:?}\n{y:?}");
        assert_eq!((x.step, x.lr.to_bits()), (y.step, y.lr.to_bits()));
        let losses = close(x.loss, y.loss, 1e-5) && close(x.l_sdf, y.l_sdf, 1e-5) && close(x.l_eik, y.l_eik, 1e-5);
        assert!(losses && close(x.grad_norm, y.grad_norm, 1e-4), "step {}: {x:?} vs {y:?}", x.step);
    }
    let init = dimer::model::Weights::random(&common::ctx(), dimer::model::Config::tiny(), 0).unwrap();
    let (wa, wb) = (model_of(&one), model_of(&two));
    let (mut apart, mut moved) = (0.0f64, 0.0f64);
    for (name, w0) in init.iter() {
        let w0 = w0.to_vec_f32().unwrap();
        let ((sa, va), (sb, vb)) = (&wa[name], &wb[name]);
        assert_eq!(sa, sb, "{name}");
        for ((x, y), z) in va.iter().zip(vb).zip(&w0) {
            apart += ((x - y) as f64).powi(2);
            moved += ((x - z) as f64).powi(2);
        }
    }
    let rel = (apart / moved).sqrt();
    eprintln!("weights: |w1 − w2| / |w1 − w0| = {rel:.2e} (|w1 − w0| = {:.3})", moved.sqrt());
    assert!(moved > 0.01, "training did not move the weights");
    assert!(rel <= 1e-2, "the two runs' weights are {rel:.2e} of their travel apart");
}

/// SIGTERM to rank 1 alone stops both ranks after the same step (rank 0 checkpoints it), and
/// `--resume` on both ranks, each loading rank 0's checkpoint from the shared run folder,
/// finishes the run. 2 processes × batch 1 against 1 × batch 2: the sums then have two terms,
/// which f32 adds the same way in either order, and halving is exact, so log and weights are
/// bit-identical.
#[test]
fn a_signal_to_one_rank_stops_both_and_both_resume() {
    let tmp = tmp_dir("train-parallel-resume");
    let data = common::tiny_dataset(&tmp, 4);
    let (one, two) = (tmp.join("one"), tmp.join("two"));
    let r = train(&data, &one, 4, 2).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let port = free_port();
    let r1 = rank_of_two(train(&data, &two, 4, 1), 1, port).stderr(Stdio::piped()).spawn().unwrap();
    let r0 = rank_of_two(train(&data, &two, 4, 1), 0, port).stderr(Stdio::piped()).spawn().unwrap();
    let t0 = Instant::now();
    while std::fs::read_to_string(two.join("log.jsonl")).map(|t| t.lines().count()).unwrap_or(0) < 1
        && t0.elapsed() < Duration::from_secs(120)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = Command::new("kill").args(["-TERM", &r1.id().to_string()]).status();
    let (o0, o1) = (r0.wait_with_output().unwrap(), r1.wait_with_output().unwrap());
    let (e0, e1) = (String::from_utf8_lossy(&o0.stderr), String::from_utf8_lossy(&o1.stderr));
    eprintln!("rank 0:\n{e0}rank 1:\n{e1}");
    let logged = common::log_of(&two).len();
    if logged < 4 {
        assert!(!o0.status.success() && e0.contains("interrupted after step"), "{e0}");
        assert!(!o1.status.success() && e1.contains("interrupted after step"), "{e1}");
        let latest = std::fs::read_to_string(two.join("latest")).unwrap();
        assert_eq!(latest.trim(), format!("ckpt-{logged:08}"), "the checkpoint is the last logged step");
    }
    let port = free_port();
    let mut c1 = rank_of_two(train(&data, &two, 4, 1), 1, port);
    let mut c0 = rank_of_two(train(&data, &two, 4, 1), 0, port);
    let r1 = c1.arg("--resume").stderr(Stdio::piped()).spawn().unwrap();
    let r0 = c0.arg("--resume").stderr(Stdio::piped()).spawn().unwrap();
    finish(r0, "resumed rank 0");
    finish(r1, "resumed rank 1");
    assert_eq!(common::log_of(&two), common::log_of(&one), "2 × batch 1, stopped and resumed, against 1 × batch 2");
    let (wa, wb) = (model_of(&one), model_of(&two));
    assert_eq!(wa.len(), wb.len());
    for (name, (_, va)) in &wa {
        let vb = &wb[name].1;
        assert!(va.iter().zip(vb).all(|(x, y)| x.to_bits() == y.to_bits()), "{name} differs");
    }
}
