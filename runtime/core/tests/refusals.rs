//! Every way an exported policy file can be wrong gets its own typed error.

mod common;

use ilq_core::{Error, Policy};

fn load(file: &[u8]) -> Result<Policy<'static, 64>, Error> {
    // Leaks one small aligned copy per call: fine in a test, keeps the borrow simple.
    let words: &'static [u64] = Box::leak(common::aligned(file).into_boxed_slice());
    Policy::<64>::load(common::as_bytes(words, file.len()))
}

fn small(edit: impl FnOnce(&mut Vec<(String, Vec<usize>, Vec<f32>)>, &mut std::collections::HashMap<String, String>)) -> Vec<u8> {
    common::policy_file(5, &[8, 8], 2, edit)
}

#[test]
fn a_good_file_loads_and_runs() {
    let p = load(&small(|_, _| {})).unwrap();
    assert_eq!((p.obs_dim(), p.act_dim(), p.env()), (5, 2, "hopper"));
    let mut a = [0.0f32; 2];
    p.forward(&[0.1, 0.2, 0.3, 0.4, 0.5], &mut a).unwrap();
    assert!(a.iter().all(|v| v.abs() < 1.0));
}

#[test]
fn truncated_files() {
    let f = small(|_, _| {});
    assert!(matches!(load(&f[..4]), Err(Error::Truncated { needed: 8, len: 4 })));
    let e = load(&f[..20]).unwrap_err();
    assert!(matches!(e, Error::HeaderLength { available: 12, .. }), "{e:?}");
    // Header intact, data cut: the tensors' offsets run past the end.
    let header_len = u64::from_le_bytes(f[..8].try_into().unwrap()) as usize;
    assert!(matches!(load(&f[..8 + header_len + 10]), Err(Error::BadOffsets { .. })));
}

#[test]
fn bad_json_and_bad_offsets() {
    let mut f = small(|_, _| {});
    f[9] = b'#';
    assert_eq!(load(&f).unwrap_err(), Error::BadHeader);
}

/// A header length of 2^63, or longer than the file, and a valid header over 64 KiB (large
/// metadata, which Python loads) were all "not valid JSON of the expected form".
#[test]
fn header_lengths_get_their_own_errors() {
    let mut g = small(|_, _| {});
    let available = g.len() - 8;
    for n in [u64::MAX, 1 << 63, available as u64 + 1] {
        g[..8].copy_from_slice(&n.to_le_bytes());
        let e = load(&g).unwrap_err();
        assert_eq!(e, Error::HeaderLength { announced: n, available });
        assert_eq!(e.to_string(), format!("the header length field says {n} bytes, but only {available} follow it"));
    }
    let big = small(|_, m| {
        m.insert("notes".into(), "x".repeat(70_000));
    });
    let e = load(&big).unwrap_err();
    assert!(matches!(e, Error::HeaderTooLong { max: 65536, .. }), "{e:?}");
    assert!(e.to_string().contains("more than the 65536 this reader takes"), "{e}");
}

#[test]
fn wrong_shapes_and_missing_tensors() {
    let e = load(&small(|t, _| t.retain(|(n, _, _)| n != "obs_std"))).unwrap_err();
    assert_eq!(e.to_string(), "tensor `obs_std` is missing");
    let e = load(&small(|t, _| {
        let k = t.iter_mut().find(|(n, _, _)| n == "layers.1.kernel").unwrap();
        k.1 = vec![4, 16];
    }))
    .unwrap_err();
    assert_eq!(e.to_string(), "tensor `layers.1.kernel` has shape [4, 16], expected [8, 16]");
}

#[test]
fn non_finite_weights() {
    let e = load(&small(|t, _| t.iter_mut().find(|(n, _, _)| n == "layers.0.bias").unwrap().2[3] = f32::NAN)).unwrap_err();
    assert_eq!(e.to_string(), "tensor `layers.0.bias` element 3 is not finite");
}

/// Found by the fuzzer (fuzz/corpus/parse_policy): finite weights can still overflow, and a
/// NaN survived to the action. Now the call fails and leaves the action buffer as it was.
#[test]
fn overflowing_weights_give_an_error_not_a_nan_action() {
    let p = load(&small(|t, _| {
        let mut set = |name: &str, cols: usize, cells: &[(usize, usize, f32)]| {
            let k = &mut t.iter_mut().find(|(n, _, _)| n == name).unwrap().2;
            for &(r, c, v) in cells {
                k[r * cols + c] = v;
            }
        };
        // Hidden unit 0 overflows to +inf, then units 0 and 1 of the next layer; the output
        // takes their difference: inf - inf = NaN.
        set("layers.0.kernel", 8, &(0..5).map(|r| (r, 0, 3e38)).collect::<Vec<_>>());
        set("layers.1.kernel", 8, &[(0, 0, 3e38), (0, 1, 3e38)]);
        set("layers.2.kernel", 2, &(0..8).map(|r| (r, 0, [1.0, -1.0][r.min(1)] * (r < 2) as u8 as f32)).collect::<Vec<_>>());
    }))
    .unwrap();
    let mut a = [7.0f32; 2];
    assert_eq!(p.forward(&[1.0; 5], &mut a), Err(Error::ActionNotFinite { index: 0 }));
    assert_eq!(a, [7.0, 7.0]);
    // Bounds whose range overflows (the fuzzer's input) or that are not ordered are refused at load.
    let e = load(&small(|t, _| {
        t.iter_mut().find(|(n, _, _)| n == "action_low").unwrap().2[0] = -3e38;
        t.iter_mut().find(|(n, _, _)| n == "action_high").unwrap().2[0] = 3e38;
    }))
    .unwrap_err();
    assert_eq!(e, Error::BadActionBounds { index: 0 });
    let e = load(&small(|t, _| t.iter_mut().find(|(n, _, _)| n == "action_low").unwrap().2[1] = 2.0)).unwrap_err();
    assert_eq!(e, Error::BadActionBounds { index: 1 });
}

#[test]
fn misaligned_buffers() {
    let f = small(|_, _| {});
    let words = common::aligned(&[&[0u8][..], &f].concat());
    let shifted = &common::as_bytes(&words, f.len() + 1)[1..];
    assert!(matches!(Policy::<64>::load(shifted), Err(Error::Misaligned { .. })));
}

#[test]
fn metadata_and_capacity() {
    let e = load(&small(|_, m| {
        m.insert("format".into(), "other/2".into());
    }))
    .unwrap_err();
    assert_eq!(e, Error::UnsupportedFormat { found: "other/2".try_into().unwrap() });
    assert!(e.to_string().starts_with("metadata `format` is `other/2`; this reader takes ilq-policy/1 (f32) and ilq-policy/2"), "{e}");
    let e = load(&common::policy_file(5, &[100], 2, |_, _| {})).unwrap_err();
    assert_eq!(e, Error::TooWide { width: 100, capacity: 64 });
}

#[test]
fn bad_calls() {
    let p = load(&small(|_, _| {})).unwrap();
    let mut a = [0.0f32; 2];
    assert_eq!(p.forward(&[0.0; 4], &mut a).unwrap_err(), Error::ObsLength { expected: 5, got: 4 });
    assert_eq!(p.forward(&[0.0; 5], &mut [0.0; 3]).unwrap_err(), Error::ActionLength { expected: 2, got: 3 });
    assert_eq!(p.forward(&[0.0, f32::INFINITY, 0.0, 0.0, 0.0], &mut a).unwrap_err(), Error::ObsNotFinite { index: 1 });
}

#[test]
fn bad_batched_calls() {
    let p = load(&small(|_, _| {})).unwrap();
    // Two activation buffers of 3 rows of the widest layer (8), and the kernels' panel.
    assert_eq!(p.scratch_len(3), 2 * 3 * 8 + 8 * 32);
    assert_eq!(p.scratch_len(1), 2 * 8);
    let (mut a, mut scratch) = ([7.0f32; 6], [0.0f32; 304]);
    assert_eq!(p.forward_batch(&[0.0; 14], &mut a, &mut scratch).unwrap_err(), Error::ObsLength { expected: 10, got: 14 });
    assert_eq!(p.forward_batch(&[], &mut a, &mut scratch).unwrap_err(), Error::ObsLength { expected: 5, got: 0 });
    assert_eq!(p.forward_batch(&[0.0; 15], &mut a[..5], &mut scratch).unwrap_err(), Error::ActionLength { expected: 6, got: 5 });
    assert_eq!(p.forward_batch(&[0.0; 15], &mut a, &mut scratch[..303]).unwrap_err(), Error::ScratchTooSmall { needed: 304, got: 303 });
    let mut obs = [0.0f32; 15];
    obs[12] = f32::NAN;
    assert_eq!(p.forward_batch(&obs, &mut a, &mut scratch).unwrap_err(), Error::ObsNotFinite { index: 12 });
    assert_eq!(a, [7.0; 6], "an error leaves the actions unchanged");
    obs[12] = 0.0;
    assert_eq!(p.forward_batch(&obs, &mut a, &mut scratch), Ok(3));
    let mut one = [0.0f32; 2];
    p.forward(&obs[..5], &mut one).unwrap();
    // The same sums in another order (row blocks and single rows tile differently).
    assert!(a[..2].iter().zip(one).all(|(b, o)| (b - o).abs() < 1e-5), "row 0 of the batch {a:?} is the single call's action {one:?}");
}

/// `obs_std` of 0 or -1 used to be "not finite".
#[test]
fn a_standard_deviation_of_zero_or_below_is_not_positive() {
    for bad in [0.0f32, -1.0] {
        let e = load(&small(|t, _| {
            t.iter_mut().find(|(n, _, _)| n == "obs_std").unwrap().2[3] = bad;
        }))
        .unwrap_err();
        assert!(matches!(e, Error::NotPositive { index: 3, .. }), "{e:?}");
        assert_eq!(e.to_string(), "tensor `obs_std`: element 3 is not positive (a standard deviation must be above 0)");
    }
}

/// A policy file with tensors beyond the actor's (critic weights, a stray copy) loaded silently.
#[test]
fn extra_tensors_are_refused_by_name() {
    for extra in ["critic.w0", "layers.3.kernel", "layers.01.kernel", "layers.0.weight"] {
        let e = load(&small(|t, _| t.push((extra.into(), vec![2], vec![0.0, 1.0])))).unwrap_err();
        assert_eq!(e, Error::UnexpectedTensor { tensor: extra.try_into().unwrap() }, "{extra}");
        assert!(e.to_string().starts_with(&format!("tensor `{extra}` is not part of an ilq-policy/1 policy")), "{e}");
    }
    // A layer the metadata does not count is extra too.
    let e = load(&small(|_, m| {
        m.insert("layers".into(), "2".into());
    }))
    .unwrap_err();
    assert!(matches!(&e, Error::UnexpectedTensor { tensor } if tensor.starts_with("layers.2.")), "{e}");
}
