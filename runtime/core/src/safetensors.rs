//! The safetensors format read in place: 8-byte little-endian header length, a JSON header
//! `{"name": {"dtype", "shape", "data_offsets"}, "__metadata__": {..}}`, then the data section.
//! Names and metadata stay borrowed from the buffer; tensors are checked against the data
//! section (in bounds, sized like their shape, non-overlapping).

use core::fmt;

use serde::de::{self, Deserialize, DeserializeSeed, Deserializer, IgnoredAny, MapAccess, Visitor};

use crate::error::{Error, name};

pub const MAX_TENSORS: usize = 32;
pub const MAX_METADATA: usize = 16;
pub const MAX_RANK: usize = 4;
/// Headers above this are refused before parsing (ours are about 1 KiB).
pub const MAX_HEADER: usize = 64 * 1024;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

/// Each dtype with the name safetensors writes for it.
const DTYPE_NAMES: [(Dtype, &str); 10] = [
    (Dtype::F64, "F64"),
    (Dtype::F32, "F32"),
    (Dtype::F16, "F16"),
    (Dtype::BF16, "BF16"),
    (Dtype::I64, "I64"),
    (Dtype::I32, "I32"),
    (Dtype::I16, "I16"),
    (Dtype::I8, "I8"),
    (Dtype::U8, "U8"),
    (Dtype::Bool, "BOOL"),
];

impl Dtype {
    fn parse(s: &str) -> Option<Dtype> {
        DTYPE_NAMES.iter().find(|(_, n)| *n == s).map(|(d, _)| *d)
    }

    /// The name in a safetensors header (`F32`, `BF16`, `I8`, ...).
    pub fn name(self) -> &'static str {
        DTYPE_NAMES.iter().find(|(d, _)| *d == self).map_or("?", |(_, n)| n)
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::F64 | Dtype::I64 => 8,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 => 2,
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    pub dtype: Dtype,
    pub shape: heapless::Vec<usize, MAX_RANK>,
    /// Byte range inside the data section.
    pub start: usize,
    pub end: usize,
}

#[derive(serde::Deserialize)]
struct RawInfo<'a> {
    dtype: &'a str,
    shape: heapless::Vec<usize, 8>,
    data_offsets: [usize; 2],
}

struct Header<'a> {
    tensors: heapless::Vec<(&'a str, RawInfo<'a>), MAX_TENSORS>,
    metadata: heapless::Vec<(&'a str, &'a str), MAX_METADATA>,
    overflow: Option<&'static str>,
}

struct Metadata<'a>(heapless::Vec<(&'a str, &'a str), MAX_METADATA>, bool);

impl<'de> Deserialize<'de> for Metadata<'de> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Metadata<'de>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of strings")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
                let mut m = Metadata(heapless::Vec::new(), false);
                while let Some((k, v)) = map.next_entry::<&'de str, &'de str>()? {
                    m.1 |= m.0.push((k, v)).is_err();
                }
                Ok(m)
            }
        }
        d.deserialize_map(V)
    }
}

/// Deserializes a header into the `Header` it borrows, so that the ~2 KB of fixed-capacity
/// vectors exist once, in the caller's frame, rather than being returned (copied) through each
/// layer of the deserializer: on a microcontroller that is the load's stack.
struct HeaderSeed<'h, 'de>(&'h mut Header<'de>);

impl<'de> DeserializeSeed<'de> for HeaderSeed<'_, 'de> {
    type Value = ();
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_map(self).map_err(|e: D::Error| de::Error::custom(e))
    }
}

impl<'de> Visitor<'de> for HeaderSeed<'_, 'de> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a safetensors header")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let h = self.0;
        while let Some(key) = map.next_key::<&'de str>()? {
            if key == "__metadata__" {
                let m: Metadata<'de> = map.next_value()?;
                h.metadata = m.0;
                if m.1 {
                    h.overflow = Some("metadata entries");
                }
            } else if h.tensors.len() == MAX_TENSORS {
                let _: IgnoredAny = map.next_value()?;
                h.overflow = Some("tensors");
            } else {
                let info: RawInfo<'de> = map.next_value()?;
                let _ = h.tensors.push((key, info));
            }
        }
        Ok(())
    }
}

/// A parsed safetensors buffer; tensors and metadata borrow from it.
#[derive(Debug)]
pub struct SafeTensors<'a> {
    tensors: heapless::Vec<(&'a str, TensorInfo), MAX_TENSORS>,
    metadata: heapless::Vec<(&'a str, &'a str), MAX_METADATA>,
    data: &'a [u8],
}

impl<'a> SafeTensors<'a> {
    pub fn parse(buf: &'a [u8]) -> Result<SafeTensors<'a>, Error> {
        let len_bytes: [u8; 8] = buf.get(..8).and_then(|b| b.try_into().ok()).ok_or(Error::Truncated { needed: 8, len: buf.len() })?;
        let n = u64::from_le_bytes(len_bytes);
        let available = buf.len() - 8;
        if n > available as u64 {
            return Err(Error::HeaderLength { announced: n, available });
        }
        if n > MAX_HEADER as u64 {
            return Err(Error::HeaderTooLong { len: n as usize, max: MAX_HEADER });
        }
        let header_end = 8 + n as usize;
        let header = &buf[8..header_end];
        // The writer pads the header with spaces to an 8-byte boundary.
        let json_len = header.iter().rposition(|&b| b != b' ').map_or(0, |i| i + 1);
        let mut h = Header { tensors: heapless::Vec::new(), metadata: heapless::Vec::new(), overflow: None };
        let mut de = serde_json_core::de::Deserializer::new(&header[..json_len], None);
        HeaderSeed(&mut h).deserialize(&mut de).map_err(|_| Error::BadHeader)?;
        de.end().map_err(|_| Error::BadHeader)?;
        if let Some(what) = h.overflow {
            let capacity = if what == "tensors" { MAX_TENSORS } else { MAX_METADATA };
            return Err(Error::TooMany { what, capacity });
        }
        let data = &buf[header_end..];
        let mut tensors: heapless::Vec<(&'a str, TensorInfo), MAX_TENSORS> = heapless::Vec::new();
        for (tname, raw) in &h.tensors {
            let tname = *tname;
            let dtype = Dtype::parse(raw.dtype).ok_or_else(|| Error::UnknownDtype { tensor: name(tname) })?;
            if raw.shape.len() > MAX_RANK {
                return Err(Error::RankTooHigh { tensor: name(tname) });
            }
            let numel = raw.shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
            let [start, end] = raw.data_offsets;
            let sized = numel.and_then(|n| n.checked_mul(dtype.size())) == Some(end.wrapping_sub(start));
            if start > end || end > data.len() || !sized {
                return Err(Error::BadOffsets { tensor: name(tname) });
            }
            if tensors.iter().any(|(_, t)| start < t.end && t.start < end) {
                return Err(Error::BadOffsets { tensor: name(tname) });
            }
            let shape = raw.shape.iter().copied().collect();
            let _ = tensors.push((tname, TensorInfo { dtype, shape, start, end }));
        }
        Ok(SafeTensors { tensors, metadata: h.metadata, data })
    }

    pub fn tensors(&self) -> impl Iterator<Item = (&'a str, &TensorInfo)> {
        self.tensors.iter().map(|(n, t)| (*n, t))
    }

    pub fn info(&self, tensor: &str) -> Option<&TensorInfo> {
        self.tensors.iter().find(|(n, _)| *n == tensor).map(|(_, t)| t)
    }

    pub fn metadata(&self, key: &str) -> Option<&'a str> {
        self.metadata.iter().find(|(k, _)| *k == key).map(|(_, v)| *v)
    }

    /// Every `__metadata__` entry, in file order.
    pub fn metadata_entries(&self) -> impl Iterator<Item = (&'a str, &'a str)> + '_ {
        self.metadata.iter().copied()
    }

    /// The elements of `tensor` as `E`, viewed in place (the data must be aligned to `E` in
    /// memory) and checked to be finite.
    pub fn view<E: Element>(&self, tensor: &str) -> Result<(&'a [E], &TensorInfo), Error> {
        let info = self.info(tensor).ok_or_else(|| Error::MissingTensor { tensor: name(tensor) })?;
        if info.dtype != E::DTYPE || cfg!(target_endian = "big") {
            return Err(Error::WrongDtype { tensor: name(tensor), expected: E::DTYPE });
        }
        let bytes: &'a [u8] = &self.data[info.start..info.end];
        // SAFETY: every bit pattern is a valid `E` (the trait is sealed to plain numbers); the
        // prefix/suffix check below rejects any misalignment, so the middle covers all bytes.
        let (pre, values, post) = unsafe { bytes.align_to::<E>() };
        if !pre.is_empty() || !post.is_empty() {
            return Err(Error::Misaligned { tensor: name(tensor) });
        }
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::NotFinite { tensor: name(tensor), index });
        }
        Ok((values, info))
    }
}

/// A bfloat16: the upper 16 bits of an f32 (sign, 8 exponent bits, 7 mantissa bits).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[repr(transparent)]
pub struct Bf16(pub u16);

impl Bf16 {
    /// The nearest bf16 (ties to even), as `ilq export --weights bf16` rounds.
    pub fn from_f32(v: f32) -> Bf16 {
        let bits = v.to_bits();
        Bf16(((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16)
    }

    pub fn to_f32(self) -> f32 {
        f32::from_bits((self.0 as u32) << 16)
    }
}

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for super::Bf16 {}
    impl Sealed for i8 {}
}

/// A tensor element [`SafeTensors::view`] reads in place: any bit pattern is a value.
pub trait Element: Copy + sealed::Sealed {
    const DTYPE: Dtype;
    fn is_finite(self) -> bool;
    fn to_f32(self) -> f32;
}

impl Element for f32 {
    const DTYPE: Dtype = Dtype::F32;
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
}

impl Element for Bf16 {
    const DTYPE: Dtype = Dtype::BF16;
    fn is_finite(self) -> bool {
        self.to_f32().is_finite()
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        Bf16::to_f32(self)
    }
}

impl Element for i8 {
    const DTYPE: Dtype = Dtype::I8;
    fn is_finite(self) -> bool {
        true
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self as f32
    }
}

/// A byte buffer with the 8-byte alignment zero-copy f32 views need (`include_bytes!` only
/// guarantees 1): `static POLICY: &Aligned<[u8]> = &Aligned(*include_bytes!("policy.safetensors"));`
#[repr(C, align(8))]
pub struct Aligned<T: ?Sized>(pub T);
