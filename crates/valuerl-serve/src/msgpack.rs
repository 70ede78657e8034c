//! openpi's wire format: msgpack with NumPy arrays (`openpi_client.msgpack_numpy`).
//!
//! An array travels as a map with binary keys: `{b"__ndarray__": True, b"data": <bytes of the
//! C-ordered array>, b"dtype": "<f4", b"shape": [..]}`; a NumPy scalar as
//! `{b"__npgeneric__": True, b"data": <value>, b"dtype": ".."}`. Everything else is plain
//! msgpack. [`decode`] turns one message into an [`Item`] tree, checking every declared size
//! against the bytes that carry it (an array's data must hold exactly `prod(shape)` items of
//! its dtype) and the nesting depth; [`encode`] writes the same format back.

use rmpv::{Value, ValueRef};
use thiserror::Error;

/// Deepest nesting a request may use (openpi's observations are two or three levels deep).
pub const MAX_DEPTH: usize = 16;

/// Most dimensions an array may declare.
pub const MAX_RANK: usize = 8;

/// A message that is not valid msgpack-numpy.
#[derive(Debug, Error, PartialEq)]
#[error("{0}")]
pub struct DecodeError(pub String);

fn bad(msg: impl Into<String>) -> DecodeError {
    DecodeError(msg.into())
}

/// The element types a NumPy array on the wire may have (`dtype.str`, little-endian or
/// byte-sized ones only: a big-endian array is refused rather than silently swapped).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// `|u1`.
    U8,
    /// `|b1`.
    Bool,
    /// `<i4`.
    I32,
    /// `<i8`.
    I64,
}

impl Dtype {
    /// Parses NumPy's `dtype.str`.
    pub fn parse(s: &str) -> Option<Dtype> {
        Some(match s {
            "<f4" => Dtype::F32,
            "<f8" => Dtype::F64,
            "|u1" => Dtype::U8,
            "|b1" => Dtype::Bool,
            "<i4" => Dtype::I32,
            "<i8" => Dtype::I64,
            _ => return None,
        })
    }

    /// NumPy's `dtype.str`.
    pub fn numpy(self) -> &'static str {
        match self {
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
            Dtype::U8 => "|u1",
            Dtype::Bool => "|b1",
            Dtype::I32 => "<i4",
            Dtype::I64 => "<i8",
        }
    }

    /// The name users write (`float32`, `uint8`, ...), as NumPy's `dtype.name`.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
            Dtype::U8 => "uint8",
            Dtype::Bool => "bool",
            Dtype::I32 => "int32",
            Dtype::I64 => "int64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::Bool => 1,
            Dtype::F32 | Dtype::I32 => 4,
            Dtype::F64 | Dtype::I64 => 8,
        }
    }
}

/// A NumPy array: C-ordered little-endian bytes of `shape` elements of `dtype`.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `prod(shape) * dtype.size()` bytes.
    pub data: Vec<u8>,
}

impl NdArray {
    /// A float32 array of `shape` (the product of `shape` must equal `values.len()`).
    pub fn f32(shape: Vec<usize>, values: &[f32]) -> NdArray {
        NdArray {
            dtype: Dtype::F32,
            shape,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// True when the array holds no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f32 (float32 exactly, float64 rounded, integers converted); `None`
    /// for bool arrays.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        let d = &self.data;
        Some(match self.dtype {
            Dtype::F32 => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            Dtype::F64 => d
                .chunks_exact(8)
                .map(|c| {
                    f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            Dtype::I32 => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32)
                .collect(),
            Dtype::I64 => d
                .chunks_exact(8)
                .map(|c| {
                    i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32
                })
                .collect(),
            Dtype::U8 => d.iter().map(|&v| f32::from(v)).collect(),
            Dtype::Bool => return None,
        })
    }
}

/// A decoded message.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    /// `None`.
    Nil,
    /// `bool` (or a NumPy bool scalar).
    Bool(bool),
    /// An integer (or a NumPy integer scalar).
    Int(i64),
    /// A float (or a NumPy float scalar).
    Float(f64),
    /// A string (or a NumPy `str_`).
    Str(String),
    /// `bytes`.
    Bytes(Vec<u8>),
    /// A list or tuple.
    List(Vec<Item>),
    /// A dict with string keys, in wire order.
    Map(Vec<(String, Item)>),
    /// A NumPy array.
    Array(NdArray),
}

impl Item {
    /// A map from `(key, item)` pairs.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Item)>) -> Item {
        Item::Map(entries.into_iter().map(|(k, v)| (k.into(), v)).collect())
    }

    /// The value of `key` when this is a map.
    pub fn get(&self, key: &str) -> Option<&Item> {
        match self {
            Item::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// What kind of item this is, for error messages.
    pub fn kind(&self) -> &'static str {
        match self {
            Item::Nil => "None",
            Item::Bool(_) => "a bool",
            Item::Int(_) => "an integer",
            Item::Float(_) => "a float",
            Item::Str(_) => "a string",
            Item::Bytes(_) => "bytes",
            Item::List(_) => "a list",
            Item::Map(_) => "a dict",
            Item::Array(_) => "an array",
        }
    }
}

/// Decodes one msgpack-numpy message (the whole of `bytes`; trailing bytes are an error).
pub fn decode(bytes: &[u8]) -> Result<Item, DecodeError> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| bad(format!("not msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(bad(format!(
            "{} bytes after the end of the msgpack value",
            rd.len()
        )));
    }
    item(&v)
}

fn key_text<'a>(k: &ValueRef<'a>) -> Option<&'a str> {
    match k {
        ValueRef::String(s) => s.into_str(),
        ValueRef::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn item(v: &ValueRef<'_>) -> Result<Item, DecodeError> {
    Ok(match v {
        ValueRef::Nil => Item::Nil,
        ValueRef::Boolean(b) => Item::Bool(*b),
        ValueRef::Integer(i) => Item::Int(
            i.as_i64()
                .ok_or_else(|| bad("an integer does not fit in 64 bits"))?,
        ),
        ValueRef::F32(f) => Item::Float(f64::from(*f)),
        ValueRef::F64(f) => Item::Float(*f),
        ValueRef::String(s) => Item::Str(
            s.into_str()
                .ok_or_else(|| bad("a string is not valid UTF-8"))?
                .to_string(),
        ),
        ValueRef::Binary(b) => Item::Bytes(b.to_vec()),
        ValueRef::Array(a) => Item::List(a.iter().map(item).collect::<Result<_, _>>()?),
        ValueRef::Map(m) => {
            let has = |name: &str| m.iter().any(|(k, _)| key_text(k) == Some(name));
            if has("__ndarray__") {
                return ndarray(m).map(Item::Array);
            }
            if has("__npgeneric__") {
                return generic(m);
            }
            let mut out = Vec::with_capacity(m.len());
            for (k, v) in m {
                let k = key_text(k).ok_or_else(|| bad("a dict key is not a string"))?;
                out.push((k.to_string(), item(v)?));
            }
            Item::Map(out)
        }
        ValueRef::Ext(..) => return Err(bad("msgpack extension types are not supported")),
    })
}

fn field<'a, 'b>(m: &'b [(ValueRef<'a>, ValueRef<'a>)], name: &str) -> Option<&'b ValueRef<'a>> {
    m.iter()
        .find(|(k, _)| key_text(k) == Some(name))
        .map(|(_, v)| v)
}

fn dtype_of(m: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<Dtype, DecodeError> {
    let s = field(m, "dtype")
        .and_then(key_text)
        .ok_or_else(|| bad("a NumPy value has no dtype string"))?;
    Dtype::parse(s).ok_or_else(|| {
        bad(format!(
            "NumPy dtype {s:?} is not supported (float32, float64, uint8, bool, int32, int64, \
             little-endian)"
        ))
    })
}

fn ndarray(m: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<NdArray, DecodeError> {
    let dtype = dtype_of(m)?;
    let Some(ValueRef::Array(dims)) = field(m, "shape") else {
        return Err(bad("a NumPy array has no shape list"));
    };
    if dims.len() > MAX_RANK {
        return Err(bad(format!(
            "a NumPy array has {} dimensions (at most {MAX_RANK})",
            dims.len()
        )));
    }
    let mut shape = Vec::with_capacity(dims.len());
    for d in dims {
        let n = match d {
            ValueRef::Integer(i) => i.as_u64().and_then(|n| usize::try_from(n).ok()),
            _ => None,
        };
        shape.push(n.ok_or_else(|| bad("a NumPy shape entry is not a non-negative integer"))?);
    }
    let Some(ValueRef::Binary(data)) = field(m, "data") else {
        return Err(bad("a NumPy array has no data bytes"));
    };
    let want = shape
        .iter()
        .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| bad(format!("NumPy shape {shape:?} overflows")))?;
    if data.len() != want {
        return Err(bad(format!(
            "a {} array of shape {shape:?} needs {want} bytes, the message carries {}",
            dtype.name(),
            data.len()
        )));
    }
    Ok(NdArray {
        dtype,
        shape,
        data: data.to_vec(),
    })
}

fn generic(m: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<Item, DecodeError> {
    let data = field(m, "data").ok_or_else(|| bad("a NumPy scalar has no data"))?;
    // The scalar travels as its Python value (`obj.item()`); its dtype only says which.
    match item(data)? {
        x @ (Item::Bool(_) | Item::Int(_) | Item::Float(_) | Item::Str(_)) => Ok(x),
        other => Err(bad(format!("a NumPy scalar holds {}", other.kind()))),
    }
}

/// Encodes `item` as msgpack-numpy (arrays with binary keys, as `openpi_client` writes them).
pub fn encode(item: &Item) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, &value(item));
    out
}

fn value(item: &Item) -> Value {
    match item {
        Item::Nil => Value::Nil,
        Item::Bool(b) => Value::Boolean(*b),
        Item::Int(i) => Value::from(*i),
        Item::Float(f) => Value::F64(*f),
        Item::Str(s) => Value::from(s.as_str()),
        Item::Bytes(b) => Value::Binary(b.clone()),
        Item::List(l) => Value::Array(l.iter().map(value).collect()),
        Item::Map(m) => Value::Map(
            m.iter()
                .map(|(k, v)| (Value::from(k.as_str()), value(v)))
                .collect(),
        ),
        Item::Array(a) => Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(a.data.clone()),
            ),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::from(a.dtype.numpy()),
            ),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(a.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_and_plain_values_round_trip() {
        let msg = Item::map([
            (
                "observation.state",
                Item::Array(NdArray::f32(vec![2, 3], &[1.0, -2.5, 3.0, 0.0, 1e-7, 9.0])),
            ),
            ("prompt", Item::Str("insert the chip".into())),
            ("n", Item::Int(-4)),
            ("x", Item::Float(0.25)),
            ("flags", Item::List(vec![Item::Bool(true), Item::Nil])),
        ]);
        let back = decode(&encode(&msg)).unwrap();
        assert_eq!(back, msg);
        let Some(Item::Array(a)) = back.get("observation.state") else {
            panic!("no array")
        };
        assert_eq!(a.to_f32().unwrap(), vec![1.0, -2.5, 3.0, 0.0, 1e-7, 9.0]);
    }

    /// Bytes as `openpi_client.msgpack_numpy.packb({"a": np.array([1.5, 2.0], np.float32),
    /// "s": np.float64(0.5)})` writes them (keys of the array map are `bytes`, the outer
    /// key a `str`), written out by hand from the msgpack spec.
    #[test]
    fn decodes_what_openpi_client_writes() {
        let mut m = vec![0x82, 0xa1, b'a', 0x84];
        m.extend([0xc4, 11]);
        m.extend(b"__ndarray__");
        m.push(0xc3);
        m.extend([0xc4, 4]);
        m.extend(b"data");
        m.extend([0xc4, 8]);
        m.extend(1.5f32.to_le_bytes());
        m.extend(2.0f32.to_le_bytes());
        m.extend([0xc4, 5]);
        m.extend(b"dtype");
        m.extend([0xa3]);
        m.extend(b"<f4");
        m.extend([0xc4, 5]);
        m.extend(b"shape");
        m.extend([0x91, 0x02]);
        m.extend([0xa1, b's', 0x83, 0xc4, 13]);
        m.extend(b"__npgeneric__");
        m.push(0xc3);
        m.extend([0xc4, 4]);
        m.extend(b"data");
        m.push(0xcb);
        m.extend(0.5f64.to_be_bytes());
        m.extend([0xc4, 5]);
        m.extend(b"dtype");
        m.extend([0xa3]);
        m.extend(b"<f8");
        let v = decode(&m).unwrap();
        let Some(Item::Array(a)) = v.get("a") else {
            panic!("no array: {v:?}")
        };
        assert_eq!((a.dtype, a.shape.clone()), (Dtype::F32, vec![2]));
        assert_eq!(a.to_f32().unwrap(), vec![1.5, 2.0]);
        assert_eq!(v.get("s"), Some(&Item::Float(0.5)));
    }

    #[test]
    fn hostile_messages_are_refused_without_allocating_their_claims() {
        let arr = |shape: Vec<Value>, data: Vec<u8>, dtype: &str| {
            let v = Value::Map(vec![
                (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                (Value::Binary(b"data".to_vec()), Value::Binary(data)),
                (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
                (Value::Binary(b"shape".to_vec()), Value::Array(shape)),
            ]);
            let mut out = Vec::new();
            rmpv::encode::write_value(&mut out, &v).unwrap();
            out
        };
        // A shape whose product overflows, one that disagrees with the data, a big-endian
        // dtype, a negative dimension.
        let huge = Value::from(u64::MAX / 2);
        assert!(decode(&arr(vec![huge.clone(), huge], vec![], "<f4"))
            .unwrap_err()
            .0
            .contains("overflows"));
        assert!(decode(&arr(vec![Value::from(3u64)], vec![0; 8], "<f4"))
            .unwrap_err()
            .0
            .contains("needs 12 bytes"));
        assert!(decode(&arr(vec![Value::from(2u64)], vec![0; 8], ">f4"))
            .unwrap_err()
            .0
            .contains("not supported"));
        assert!(decode(&arr(vec![Value::from(-1i64)], vec![], "<f4")).is_err());
        // An array header claiming 2^32 - 1 entries in a five-byte message.
        assert!(decode(&[0xdd, 0xff, 0xff, 0xff, 0xff]).is_err());
        // Nesting deeper than MAX_DEPTH.
        let deep = vec![0x91; MAX_DEPTH + 2];
        assert!(decode(&deep).is_err());
        // A truncated string, and trailing bytes.
        assert!(decode(&[0xa5, b'a']).unwrap_err().0.contains("not msgpack"));
        assert!(decode(&[0xc0, 0xc0])
            .unwrap_err()
            .0
            .contains("after the end"));
        // A non-string key.
        assert!(decode(&[0x81, 0x01, 0x02]).unwrap_err().0.contains("key"));
    }
}
