//! Typed arrays of numbers (`Format::decode_typed` / `encode_typed`) and `Format::validate`.

use std::time::Instant;
use tca::format::{compile, read_le, write_le, LeNum, NumArray, Nums, Prim, Typed};
use tca::json;

fn window(nj: usize, ni: usize) -> (Typed, serde_json::Value) {
    let h: Vec<f32> = (0..nj * ni).map(|k| k as f32 * 0.5).collect();
    let m: Vec<u8> = (0..nj * ni).map(|k| (k % 256) as u8).collect();
    let typed = Typed::Struct(vec![
        (Some("version".into()), Typed::Value(json!(7))),
        (Some("nj".into()), Typed::Value(json!(nj))),
        (Some("ni".into()), Typed::Value(json!(ni))),
        (Some("h".into()), NumArray::new(vec![nj, ni], h.clone()).into()),
        (Some("m".into()), NumArray::new(vec![nj, ni], m.clone()).into()),
        (Some("pose".into()), NumArray::new(vec![3], vec![1.0f64, 2.0, 3.0]).into()),
    ]);
    let rows = |v: Vec<serde_json::Value>| -> Vec<serde_json::Value> {
        (0..nj).map(|j| serde_json::Value::Array(v[j * ni..(j + 1) * ni].to_vec())).collect()
    };
    let plain = json!({
        "version": 7, "nj": nj, "ni": ni,
        "h": rows(h.iter().map(|x| json!(*x as f64)).collect()),
        "m": rows(m.iter().map(|x| json!(*x)).collect()),
        "pose": [1.0, 2.0, 3.0],
    });
    (typed, plain)
}

const WINDOW: &str = "{version: int, nj: int, ni: int, h: <float:nj,ni>, m: <ubyte:nj,ni>, pose: [double:3]}";

#[test]
fn typed_arrays_have_the_bytes_of_json_arrays() {
    let f = compile(WINDOW).unwrap();
    for (nj, ni) in [(3, 4), (1, 1), (5, 0)] {
        let (typed, plain) = window(nj, ni);
        let b = f.encode_typed(&typed).unwrap();
        assert_eq!(b, f.encode(&plain).unwrap());
        assert_eq!(f.decode_typed(&b).unwrap(), typed);
        f.validate(&b).unwrap();
        // a plain JSON value through the typed encoder
        assert_eq!(f.encode_typed(&Typed::Value(plain.clone())).unwrap(), b);
    }
    let (typed, _) = window(3, 4);
    let t = f.decode_typed(&f.encode_typed(&typed).unwrap()).unwrap();
    assert_eq!(t.get("h").unwrap().array().unwrap().nums.as_f32().unwrap()[3], 1.5);
    assert_eq!(t.get("version").unwrap().value().unwrap(), &json!(7));
}

fn same<T: LeNum + PartialEq + std::fmt::Debug>(raw: &[u8], v: &[T]) {
    assert_eq!(read_le::<T>(raw), v);
}

#[test]
fn every_number_type_round_trips() {
    macro_rules! check {
        ($name:expr, $v:expr) => {{
            let v = $v;
            let n = v.len();
            let f = compile(&format!("{{n: uint, a: <{}:n>, b: [{}:2,2]}}", $name, $name)).unwrap();
            let fixed: Vec<_> = v.iter().cycle().take(4).cloned().collect();
            let t = Typed::Struct(vec![
                (None, Typed::Value(json!(n))),
                (None, NumArray::new(vec![n], v.clone()).into()),
                (None, NumArray::new(vec![2, 2], fixed.clone()).into()),
            ]);
            let b = f.encode_typed(&t).unwrap();
            let back = f.decode_typed(&b).unwrap();
            match back {
                Typed::Struct(fields) => {
                    assert_eq!(fields[1].1, Typed::Array(NumArray::new(vec![n], v.clone())), $name);
                    assert_eq!(fields[2].1, Typed::Array(NumArray::new(vec![2, 2], fixed)), $name);
                }
                other => panic!("{other:?}"),
            }
            let mut raw = Vec::new();
            write_le(&v, &mut raw);
            assert_eq!(&b[4..4 + raw.len()], &raw[..]);
            same(&raw, &v);
        }};
    }
    check!("byte", vec![i8::MIN, -1, 0, i8::MAX]);
    check!("ubyte", vec![0u8, 1, 255]);
    check!("short", vec![i16::MIN, 0, i16::MAX]);
    check!("ushort", vec![0u16, u16::MAX]);
    check!("int", vec![i32::MIN, 5, i32::MAX]);
    check!("uint", vec![0u32, u32::MAX]);
    check!("long", vec![i64::MIN, 0, i64::MAX]);
    check!("ulong", vec![0u64, u64::MAX]);
    check!("float", vec![-1.5f32, 0.0, f32::MAX]);
    check!("double", vec![f64::MIN, -0.0, 1e300]);
}

#[test]
fn wrong_types_and_shapes_name_the_field() {
    let f = compile(WINDOW).unwrap();
    let (typed, _) = window(3, 4);
    let with = |k: usize, t: Typed| -> Typed {
        match typed.clone() {
            Typed::Struct(mut fields) => {
                fields[k].1 = t;
                Typed::Struct(fields)
            }
            _ => unreachable!(),
        }
    };
    let e = f.encode_typed(&with(3, NumArray::new(vec![4, 3], vec![0f32; 12]).into())).unwrap_err();
    assert!(e.0.contains("at .h") && e.0.contains("shape"), "{e}");
    let e = f.encode_typed(&with(3, NumArray::new(vec![3, 4], vec![0f64; 12]).into())).unwrap_err();
    assert!(e.0.contains("at .h") && e.0.contains("float") && e.0.contains("double"), "{e}");
    let e = f.encode_typed(&with(4, NumArray::new(vec![3, 4], vec![0u8; 11]).into())).unwrap_err();
    assert!(e.0.contains("at .m"), "{e}");
    let e = f.encode_typed(&with(0, NumArray::new(vec![1], vec![0i32]).into())).unwrap_err();
    assert!(e.0.contains("at .version"), "{e}");
    assert_eq!(Nums::read_le(Prim::Boolean, &[0]), None);
}

#[test]
fn validate_accepts_what_the_wire_does_and_builds_nothing() {
    // NaN is valid on the wire (Python accepts it); only JSON cannot hold it
    let f = compile("{n: uint, h: <float:n>}").unwrap();
    let mut b = 2u32.to_le_bytes().to_vec();
    write_le(&[f32::NAN, 1.0], &mut b);
    f.validate(&b).unwrap();
    assert!(f.check(&b).is_err() && f.decode(&b).is_err());
    let t = f.decode_typed(&b).unwrap();
    assert!(t.get("h").unwrap().array().unwrap().nums.as_f32().unwrap()[0].is_nan());
    // the wire's errors still are errors, the same as decode's
    for bad in [&b[..b.len() - 1], &[3, 0, 0, 0][..]] {
        assert_eq!(f.validate(bad).unwrap_err(), f.decode(bad).unwrap_err());
    }
    let g = compile("{nj: uint, ni: uint, ok: <boolean:nj,ni>}").unwrap();
    let mut b = [2u32.to_le_bytes(), 3u32.to_le_bytes()].concat();
    b.extend([1, 0, 1, 0, 2, 1]);
    let e = g.validate(&b).unwrap_err();
    assert!(e.0.contains("at .ok[1][1]"), "{e}");
    assert_eq!(e, g.decode(&b).unwrap_err());
    // 16 MiB of floats in any shape: a bounds check, not a walk over the elements
    let big = compile("{nj: uint, ni: uint, h: <float:nj,ni>}").unwrap();
    let n = (16usize << 20) / 4 - 2;
    let mut body = [2u32.to_le_bytes(), (n as u32 / 2).to_le_bytes()].concat();
    body.extend(vec![0xffu8; 4 * n]); // NaNs
    let t = Instant::now();
    for _ in 0..1000 {
        big.validate(&body).unwrap();
    }
    let each = t.elapsed() / 1000;
    assert!(each.as_micros() < 50, "validate of 16 MiB took {each:?}");
    let e = compile("{nj: uint, ni: uint, h: <float:nj,ni>}").unwrap();
    let mut zero = [u32::MAX.to_le_bytes(), 0u32.to_le_bytes()].concat();
    assert!(e.validate(&zero).is_ok() || e.validate(&zero).unwrap_err().0.contains("empty lists"));
    zero = [0u32.to_le_bytes(), u32::MAX.to_le_bytes()].concat();
    e.validate(&zero).unwrap();
}

/// `tca bench formats --rust` (tools/bench_formats.py) runs this with `cargo test --release
/// --test typed -- --ignored --exact rust_bench`; it prints one `TCA_BENCH {json}` line of
/// per-operation medians in microseconds.
#[test]
#[ignore]
fn rust_bench() {
    let var = |k: &str, d: usize| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let (n, nj, ni, reps) = (var("TCA_BENCH_N", 100_000), var("TCA_BENCH_NJ", 100), var("TCA_BENCH_NI", 160), var("TCA_BENCH_REPS", 200));
    fn median(reps: usize, mut f: impl FnMut()) -> f64 {
        let mut t: Vec<f64> = (0..reps)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.partial_cmp(b).unwrap());
        (t[t.len() / 2] * 100.0).round() / 100.0
    }
    let mut out = serde_json::Map::new();
    // floats
    let f = compile("{n: int, a: <float:n>}").unwrap();
    let a: Vec<f32> = (0..n).map(|k| (k as f32).sin()).collect();
    let typed = Typed::Struct(vec![(None, Typed::Value(json!(n))), (None, NumArray::new(vec![n], a.clone()).into())]);
    let plain = json!({"n": n, "a": a.iter().map(|x| *x as f64).collect::<Vec<_>>()});
    let data = f.encode_typed(&typed).unwrap();
    let mut r = serde_json::Map::new();
    r.insert("typed_encode_us".into(), json!(median(reps, || drop(f.encode_typed(&typed).unwrap()))));
    r.insert("typed_decode_us".into(), json!(median(reps, || drop(f.decode_typed(&data).unwrap()))));
    r.insert("validate_us".into(), json!(median(reps, || f.validate(&data).unwrap())));
    r.insert("check_us".into(), json!(median(reps, || f.check(&data).unwrap())));
    let few = (reps / 10).max(5);
    r.insert("json_encode_us".into(), json!(median(few, || drop(f.encode(&plain).unwrap()))));
    r.insert("json_decode_us".into(), json!(median(few, || drop(f.decode(&data).unwrap()))));
    out.insert("floats".into(), serde_json::Value::Object(r));
    // the map window
    let w = compile(
        "{version: int, x0: double, y0: double, res: double, ny: int, nx: int, j0: int, i0: int, nj: int, ni: int, \
         h: <float:nj,ni>, v: <float:nj,ni>, m: <float:nj,ni>}",
    )
    .unwrap();
    let layer = |s: f32| -> Vec<f32> { (0..nj * ni).map(|k| if k % ni < ni / 3 { f32::NAN } else { k as f32 * s }).collect() };
    let mut fields: Vec<(Option<String>, Typed)> = [
        ("version", json!(7)), ("x0", json!(-1.0)), ("y0", json!(-4.0)), ("res", json!(0.05)), ("ny", json!(nj + 40)),
        ("nx", json!(ni + 200)), ("j0", json!(20)), ("i0", json!(100)), ("nj", json!(nj)), ("ni", json!(ni)),
    ]
    .into_iter()
    .map(|(k, v)| (Some(k.to_string()), Typed::Value(v)))
    .collect();
    for (k, s) in [("h", 0.5), ("v", 0.25), ("m", 0.75)] {
        fields.push((Some(k.into()), NumArray::new(vec![nj, ni], layer(s)).into()));
    }
    let typed = Typed::Struct(fields);
    let data = w.encode_typed(&typed).unwrap();
    let mut r = serde_json::Map::new();
    r.insert("typed_encode_us".into(), json!(median(reps, || drop(w.encode_typed(&typed).unwrap()))));
    r.insert("typed_decode_us".into(), json!(median(reps, || drop(w.decode_typed(&data).unwrap()))));
    r.insert("validate_us".into(), json!(median(reps, || w.validate(&data).unwrap())));
    r.insert("check_us".into(), json!("NaN cells: not JSON, check and decode refuse them"));
    out.insert("window".into(), serde_json::Value::Object(r));
    out.insert("reps".into(), json!(reps));
    println!("TCA_BENCH {}", serde_json::Value::Object(out));
}
