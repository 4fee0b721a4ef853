//! glsl/layout.comp: permute, transpose, slice, concat, reshape, broadcast_to, copy and
//! copy_strided against exact CPU references that walk multi-indices; tape gradients.
use crate::common::*;
use dimer::ops::binary::mul;
use dimer::ops::layout::{broadcast_to, concat, copy, copy_strided, permute, reshape, slice, transpose, View};
use dimer::{DType, Error, Tape, Tensor};

/// Distinct, exactly representable values (bit-exact comparisons).
fn iota(n: usize, salt: u32) -> Vec<u32> {
    (0..n as u32).map(|i| i.wrapping_mul(2654435761).wrapping_add(salt)).collect()
}

fn cpu_permute<T: Copy>(x: &[T], dims: &[usize], perm: &[usize]) -> Vec<T> {
    let od: Vec<usize> = perm.iter().map(|&p| dims[p]).collect();
    (0..x.len())
        .map(|i| {
            let oi = unravel(i, &od);
            let mut xi = vec![0; dims.len()];
            for (k, &p) in perm.iter().enumerate() {
                xi[p] = oi[k];
            }
            x[ravel(&xi, dims)]
        })
        .collect()
}

fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for p in permutations(n - 1) {
        for pos in 0..=p.len() {
            let mut q = p.clone();
            q.insert(pos, n - 1);
            out.push(q);
        }
    }
    out
}

#[test]
fn permute_rank4_all_and_rank6_some_match_reference() {
    gpu_test(|c| {
        let dims = [3usize, 5, 2, 7];
        let x = iota(dims.iter().product(), 1);
        let xt = Tensor::from_u32(c, &x, dims).unwrap();
        let perms = permutations(4);
        assert_eq!(perms.len(), 24);
        for p in &perms {
            let y = permute(&xt, p).unwrap();
            let od: Vec<usize> = p.iter().map(|&d| dims[d]).collect();
            assert_eq!(y.dims(), &od[..]);
            assert_eq!(y.to_vec_u32().unwrap(), cpu_permute(&x, &dims, p), "permute {dims:?} by {p:?}");
        }
        let dims6 = [2usize, 3, 1, 4, 5, 3];
        let x6: Vec<f32> = Rng::new(31).vec_normal(dims6.iter().product(), 1.0);
        let t6 = Tensor::from_f32(c, &x6, dims6).unwrap();
        let perms6 = permutations(6);
        for p in
            perms6.iter().step_by(37).chain([&vec![5, 4, 3, 2, 1, 0], &vec![0, 1, 2, 3, 4, 5], &vec![1, 0, 2, 3, 5, 4]])
        {
            let y = permute(&t6, p).unwrap().to_vec_f32().unwrap();
            let want = cpu_permute(&x6, &dims6, p);
            assert!(y.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "permute {dims6:?} by {p:?}");
        }
    });
}

#[test]
fn transpose_matches_reference() {
    gpu_test(|c| {
        for (dims, d0, d1) in
            [(vec![7usize, 33], 0, 1), (vec![4, 9, 11], 0, 2), (vec![5, 6, 7, 8], 1, 3), (vec![13], 0, 0)]
        {
            let x = iota(dims.iter().product(), 7);
            let xt = Tensor::from_u32(c, &x, dims.clone()).unwrap();
            let mut p: Vec<usize> = (0..dims.len()).collect();
            p.swap(d0, d1);
            let y = transpose(&xt, d0, d1).unwrap();
            assert_eq!(y.to_vec_u32().unwrap(), cpu_permute(&x, &dims, &p), "transpose {dims:?} {d0} {d1}");
        }
    });
}

/// `cast::transpose_f16` ([batch, rows, cols] → [batch, cols, rows] in 16-bit moves) at odd
/// sizes (elements straddle 32-bit words), one row, one column, batches; bad inputs are errors.
#[test]
fn transpose_f16_matches_reference() {
    gpu_test(|c| {
        if !c.caps().storage_16bit {
            eprintln!("skipped: {} lacks 16-bit storage", c.info().name);
            return;
        }
        for (b, r, k) in [(1usize, 7usize, 5usize), (2, 3, 9), (3, 1, 11), (1, 13, 1), (2, 64, 40), (1, 1, 1)] {
            // Distinct values, exact in f16 (integers below 2048).
            let x: Vec<f32> = (0..b * r * k).map(|i| ((i * 37) % 2039) as f32 - 1000.0).collect();
            let xh: Vec<half::f16> = x.iter().map(|&v| half::f16::from_f32(v)).collect();
            let xt = Tensor::from_f16(c, &xh, [b, r, k]).unwrap();
            let y = dimer::ops::cast::transpose_f16(&xt, b, r, k).unwrap();
            assert_eq!(y.dims(), &[b, k, r]);
            assert_eq!(y.dtype(), DType::F16);
            assert_eq!(y.to_vec_f32().unwrap(), cpu_permute(&x, &[b, r, k], &[0, 2, 1]), "transpose_f16 {b}x{r}x{k}");
        }
        let xh = Tensor::from_f16(c, &[half::f16::ONE; 6], [2, 3]).unwrap();
        assert!(dimer::ops::cast::transpose_f16(&xh, 1, 2, 4).is_err(), "a shape that does not cover the tensor");
        let xf = Tensor::from_f32(c, &[1.0; 6], [2, 3]).unwrap();
        assert!(matches!(dimer::ops::cast::transpose_f16(&xf, 1, 2, 3), Err(Error::DType { .. })));
    });
}

fn cpu_slice(x: &[u32], dims: &[usize], dim: usize, start: usize, len: usize) -> Vec<u32> {
    let mut od = dims.to_vec();
    od[dim] = len;
    let n: usize = od.iter().product();
    (0..n)
        .map(|i| {
            let mut idx = unravel(i, &od);
            idx[dim] += start;
            x[ravel(&idx, dims)]
        })
        .collect()
}

#[test]
fn slice_at_edges_matches_reference() {
    gpu_test(|c| {
        for dims in [vec![37usize], vec![5, 6, 7], vec![2, 3, 4, 5, 6, 7]] {
            let x = iota(dims.iter().product(), 3);
            let xt = Tensor::from_u32(c, &x, dims.clone()).unwrap();
            for dim in 0..dims.len() {
                let n = dims[dim];
                for (start, len) in [(0, 1), (0, n), (n - 1, 1), (1, n - 1), (n / 2, n - n / 2), (n, 0)] {
                    let y = slice(&xt, dim, start, len).unwrap();
                    let mut od = dims.clone();
                    od[dim] = len;
                    assert_eq!(y.dims(), &od[..]);
                    assert_eq!(
                        y.to_vec_u32().unwrap(),
                        cpu_slice(&x, &dims, dim, start, len),
                        "slice {dims:?} dim {dim} [{start}+{len}]"
                    );
                }
            }
        }
    });
}

#[test]
fn concat_of_three_along_each_dim_matches_reference() {
    gpu_test(|c| {
        let base = [4usize, 3, 5, 2];
        for dim in 0..base.len() {
            let sizes = [base[dim], 1, base[dim] + 2];
            let parts: Vec<(Vec<u32>, Vec<usize>)> = sizes
                .iter()
                .enumerate()
                .map(|(k, &s)| {
                    let mut d = base.to_vec();
                    d[dim] = s;
                    (iota(d.iter().product(), 1000 * k as u32 + 1), d)
                })
                .collect();
            let ts: Vec<Tensor> = parts.iter().map(|(v, d)| Tensor::from_u32(c, v, d.clone()).unwrap()).collect();
            let refs: Vec<&Tensor> = ts.iter().collect();
            let y = concat(&refs, dim).unwrap();
            let mut od = base.to_vec();
            od[dim] = sizes.iter().sum();
            assert_eq!(y.dims(), &od[..]);
            let n: usize = od.iter().product();
            let want: Vec<u32> = (0..n)
                .map(|i| {
                    let mut idx = unravel(i, &od);
                    let mut k = 0;
                    while idx[dim] >= sizes[k] {
                        idx[dim] -= sizes[k];
                        k += 1;
                    }
                    parts[k].0[ravel(&idx, &parts[k].1)]
                })
                .collect();
            assert_eq!(y.to_vec_u32().unwrap(), want, "concat along {dim}");
        }
    });
}

#[test]
fn reshape_shares_the_buffer_and_broadcast_to_repeats() {
    gpu_test(|c| {
        let x: Vec<f32> = Rng::new(32).vec_normal(60, 1.0);
        let xt = Tensor::from_f32(c, &x, [3, 4, 5]).unwrap();
        let r = reshape(&xt, [12, 5]).unwrap();
        assert_eq!(r.dims(), &[12, 5]);
        assert_eq!(r.addr(), xt.addr(), "reshape must not copy");
        assert_ne!(r.id(), xt.id());
        assert_eq!(r.to_vec_f32().unwrap(), x);
        let cp = copy(&xt).unwrap();
        assert_ne!(cp.addr(), xt.addr());
        assert_eq!(cp.to_vec_f32().unwrap(), x);
        for (src, dst) in [
            (vec![3usize, 1, 5], vec![2usize, 3, 4, 5]),
            (vec![1], vec![7, 3]),
            (vec![4, 1], vec![4, 6]),
            (vec![2, 3], vec![2, 3]),
        ] {
            let n: usize = src.iter().product();
            let v = iota(n, 9);
            let t = Tensor::from_u32(c, &v, src.clone()).unwrap();
            let y = broadcast_to(&t, dst.clone()).unwrap();
            assert_eq!(y.dims(), &dst[..]);
            let m: usize = dst.iter().product();
            let lead = dst.len() - src.len();
            let want: Vec<u32> = (0..m)
                .map(|i| {
                    let oi = unravel(i, &dst);
                    let si: Vec<usize> =
                        src.iter().enumerate().map(|(d, &s)| if s == 1 { 0 } else { oi[lead + d] }).collect();
                    v[ravel(&si, &src)]
                })
                .collect();
            assert_eq!(y.to_vec_u32().unwrap(), want, "broadcast_to {src:?} -> {dst:?}");
        }
    });
}

#[test]
fn copy_strided_accumulates_into_a_block() {
    gpu_test(|c| {
        // dst [6, 8] += transpose(src [3, 4]) into rows 2..6, cols 1..4.
        let mut rng = Rng::new(33);
        let s = rng.vec_normal(12, 1.0);
        let d = rng.vec_normal(48, 1.0);
        let st = Tensor::from_f32(c, &s, [3, 4]).unwrap();
        let dt = Tensor::from_f32(c, &d, [6, 8]).unwrap();
        copy_strided(
            &st,
            View { offset: 0, strides: &[1, 4] },
            &dt,
            View { offset: 2 * 8 + 1, strides: &[8, 1] },
            &[4, 3],
            true,
        )
        .unwrap();
        let mut want: Vec<f64> = to_f64(&d);
        for i in 0..4 {
            for j in 0..3 {
                want[(2 + i) * 8 + 1 + j] += s[j * 4 + i] as f64;
            }
        }
        assert_close("copy_strided accumulate", &dt.to_vec_f32().unwrap(), &want, 1e-6, 1e-7);
        // Plain copy overwrites.
        copy_strided(
            &st,
            View { offset: 0, strides: &[4, 1] },
            &dt,
            View { offset: 0, strides: &[8, 1] },
            &[3, 4],
            false,
        )
        .unwrap();
        let got = dt.to_vec_f32().unwrap();
        for i in 0..3 {
            assert_eq!(&got[i * 8..i * 8 + 4], &s[i * 4..i * 4 + 4]);
        }
        // Invalid views.
        let bad = |r: dimer::Result<()>| matches!(r, Err(Error::Invalid { op: "copy_strided", .. }));
        assert!(bad(copy_strided(
            &st,
            View { offset: 1, strides: &[4, 1] },
            &dt,
            View { offset: 0, strides: &[8, 1] },
            &[3, 4],
            false
        )));
        assert!(bad(copy_strided(
            &st,
            View { offset: 0, strides: &[4, 1] },
            &dt,
            View { offset: 0, strides: &[1, 1] },
            &[3, 4],
            false
        )));
        assert!(bad(copy_strided(
            &st,
            View { offset: 0, strides: &[4, 1] },
            &dt,
            View { offset: 0, strides: &[8, 0] },
            &[3, 4],
            true
        )));
        assert!(bad(copy_strided(
            &st,
            View { offset: 0, strides: &[4] },
            &dt,
            View { offset: 0, strides: &[8, 1] },
            &[3, 4],
            false
        )));
        assert!(bad(copy_strided(
            &st,
            View { offset: 0, strides: &[4, 1] },
            &st,
            View { offset: 0, strides: &[4, 1] },
            &[3, 4],
            false
        )));
        let tracked = Tape::new().watch(&dt);
        assert!(bad(copy_strided(
            &st,
            View { offset: 0, strides: &[4, 1] },
            &tracked,
            View { offset: 0, strides: &[8, 1] },
            &[3, 4],
            false
        )));
    });
}

#[test]
fn large_transpose_spills_into_grid_y() {
    // 4097 · 4099 = 16_793_603 > 65535 · 256 elements.
    const R: usize = 4097;
    const C: usize = 4099;
    gpu_test(|c| {
        let x = iota(R * C, 5);
        let xt = Tensor::from_u32(c, &x, [R, C]).unwrap();
        let y = transpose(&xt, 0, 1).unwrap().to_vec_u32().unwrap();
        for j in 0..C {
            for i in 0..R {
                assert!(y[j * R + i] == x[i * C + j], "transpose [{R},{C}] at ({j},{i})");
            }
        }
    });
}

#[test]
fn layout_invalid_inputs_are_errors_naming_the_op() {
    gpu_test(|c| {
        let x = Tensor::zeros(c, [2, 3, 4], DType::F32).unwrap();
        let inv = |r: dimer::Result<Tensor>, op: &str| matches!(r, Err(Error::Invalid { op: o, .. }) if o == op);
        let shp = |r: dimer::Result<Tensor>, op: &str| matches!(r, Err(Error::Shape { op: o, .. }) if o == op);
        assert!(inv(permute(&x, &[0, 1]), "permute"));
        assert!(inv(permute(&x, &[0, 1, 1]), "permute"));
        assert!(inv(permute(&x, &[0, 1, 3]), "permute"));
        assert!(inv(transpose(&x, 0, 3), "transpose"));
        assert!(inv(slice(&x, 3, 0, 1), "slice"));
        assert!(inv(slice(&x, 1, 2, 2), "slice"));
        assert!(inv(slice(&x, 1, usize::MAX, 2), "slice"));
        assert!(inv(concat(&[], 0), "concat"));
        assert!(inv(concat(&[&x, &x], 3), "concat"));
        let y = Tensor::zeros(c, [2, 5, 4], DType::F32).unwrap();
        assert!(shp(concat(&[&x, &y], 0), "concat"));
        assert!(concat(&[&x, &y], 1).is_ok());
        let r2 = Tensor::zeros(c, [2, 3], DType::F32).unwrap();
        assert!(shp(concat(&[&x, &r2], 0), "concat"));
        let u = Tensor::from_u32(c, &[0; 24], [2, 3, 4]).unwrap();
        assert!(matches!(concat(&[&x, &u], 0), Err(Error::DType { op: "concat", .. })));
        assert!(shp(reshape(&x, [5, 5]), "reshape"));
        assert!(shp(broadcast_to(&x, [3, 4]), "broadcast_to"));
        assert!(shp(broadcast_to(&x, [2, 6, 4]), "broadcast_to"));
        let h = Tensor::from_f16(c, &[half::f16::ZERO; 4], 4).unwrap();
        assert!(matches!(permute(&h, &[0]), Err(Error::DType { op: "permute", .. })));
        // Rank 7 that cannot merge.
        let r7 = Tensor::zeros(c, [2, 2, 2, 2, 2, 2, 2], DType::F32).unwrap();
        assert!(inv(permute(&r7, &[6, 5, 4, 3, 2, 1, 0]), "permute"));
        assert!(permute(&r7, &[0, 1, 2, 3, 4, 6, 5]).is_ok(), "rank 7 that merges to <= 6 dims works");
    });
}

#[test]
fn layout_tape_matches_finite_differences() {
    gpu_test(|_| {
        let mut rng = Rng::new(34);
        let x = rng.vec_normal(2 * 3 * 4 * 2, 1.0);
        let d4 = vec![2usize, 3, 4, 2];
        // Weight by a non-uniform tensor after the op so positions matter.
        gradcheck("permute", &[(x.clone(), d4.clone())], |t| permute(&t[0], &[2, 0, 3, 1]), 1e-2, 2e-3, 48);
        gradcheck("transpose", &[(x.clone(), d4.clone())], |t| transpose(&t[0], 1, 3), 1e-2, 2e-3, 48);
        gradcheck("slice", &[(x.clone(), d4.clone())], |t| slice(&t[0], 2, 1, 2), 1e-2, 2e-3, 48);
        gradcheck(
            "reshape",
            &[(x.clone(), d4.clone())],
            |t| mul(&reshape(&t[0], [6, 8])?, &reshape(&t[0], [6, 8])?),
            1e-2,
            2e-3,
            48,
        );
        gradcheck("copy", &[(x.clone(), d4.clone())], |t| copy(&t[0]), 1e-2, 2e-3, 48);
        gradcheck("concat([x, x])", &[(x.clone(), d4.clone())], |t| concat(&[&t[0], &t[0]], 1), 1e-2, 2e-3, 48);
        let a = rng.vec_normal(6, 1.0);
        let b = rng.vec_normal(2 * 3, 1.0);
        let cc = rng.vec_normal(2 * 4, 1.0);
        gradcheck(
            "concat([a, b, c], 1)",
            &[(a, vec![2, 3]), (b, vec![2, 3]), (cc, vec![2, 4])],
            |t| concat(&[&t[0], &t[1], &t[2]], 1),
            1e-2,
            2e-3,
            8,
        );
        let v = rng.vec_normal(5, 1.0);
        gradcheck("broadcast_to", &[(v, vec![5, 1])], |t| broadcast_to(&t[0], [3, 5, 4]), 1e-2, 2e-3, 5);
    });
}

#[test]
fn reshape_is_recorded_and_gradients_take_input_shapes() {
    gpu_test(|c| {
        let tape = Tape::new();
        let x = tape.watch(&Tensor::from_f32(c, &(0..12).map(|i| i as f32).collect::<Vec<_>>(), [3, 4]).unwrap());
        let r = reshape(&x, [2, 6]).unwrap();
        assert_eq!(tape.len(), 1, "reshape must be recorded");
        let s = slice(&r, 1, 2, 3).unwrap();
        let g = tape.backward_with(&s, &Tensor::full(c, [2, 3], 1.0).unwrap()).unwrap();
        let gx = g.get(&x).unwrap();
        assert_eq!(gx.dims(), &[3, 4]);
        // Ones where the slice [.., 2..5] of the [2, 6] view reads: flat 2,3,4 and 8,9,10.
        let want: Vec<f32> = (0..12).map(|i| if [2, 3, 4, 8, 9, 10].contains(&i) { 1.0 } else { 0.0 }).collect();
        assert_eq!(gx.to_vec_f32().unwrap(), want);
    });
}
