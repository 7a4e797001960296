//! The messages of openpi's policy-server protocol: msgpack maps, numpy arrays inside them written as
//! openpi's `msgpack_numpy` writes them — a map with the byte-string keys `__ndarray__` (true), `data`
//! (the raw little-endian bytes), `dtype` (numpy's `dtype.str`, e.g. `|u1`, `<f4`) and `shape`.
//! Requests carry `observation/image`, `observation/wrist_image`, `observation/state` and `prompt`; a reply
//! carries `actions` (`[K, action_dim]`, `<f4`) and `server_timing`; an error is a text message.

use rmpv::Value;

use super::policy::{ActionChunk, Frame, Observation, MAX_FRAME_SIDE};
use crate::error::{Result, TrainError};

pub const IMAGE: &str = "observation/image";
pub const WRIST_IMAGE: &str = "observation/wrist_image";
pub const STATE: &str = "observation/state";
pub const PROMPT: &str = "prompt";

/// Nested maps and arrays deeper than this are refused (an observation is two levels deep).
const MAX_DEPTH: usize = 16;

fn bad(reason: impl Into<String>) -> TrainError {
    TrainError::Request(reason.into())
}

/// A map key as text: msgpack str, or bin holding UTF-8 (numpy-array fields are byte strings).
fn key_text(key: &Value) -> Option<&str> {
    match key {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn field<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(name))
        .map(|(_, v)| v)
}

/// A decoded numpy array: its dtype string, shape and raw bytes.
struct Array<'a> {
    dtype: &'a str,
    shape: Vec<usize>,
    data: &'a [u8],
}

fn array<'a>(value: &'a Value, what: &str) -> Result<Array<'a>> {
    let Value::Map(map) = value else {
        return Err(bad(format!("{what}: not a numpy array")));
    };
    if !matches!(field(map, "__ndarray__"), Some(Value::Boolean(true))) {
        return Err(bad(format!("{what}: not a numpy array")));
    }
    let dtype = match field(map, "dtype") {
        Some(v) => key_text(v).ok_or_else(|| bad(format!("{what}: dtype is not text")))?,
        None => return Err(bad(format!("{what}: no dtype"))),
    };
    let data = match field(map, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        _ => return Err(bad(format!("{what}: no data bytes"))),
    };
    let shape = match field(map, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| {
                d.as_u64()
                    .and_then(|d| usize::try_from(d).ok())
                    .ok_or_else(|| bad(format!("{what}: shape holds {d}")))
            })
            .collect::<Result<Vec<_>>>()?,
        _ => return Err(bad(format!("{what}: no shape"))),
    };
    Ok(Array { dtype, shape, data })
}

fn frame(value: &Value, what: &str) -> Result<Frame> {
    let a = array(value, what)?;
    if a.dtype != "|u1" {
        return Err(bad(format!(
            "{what}: dtype {} (uint8 frames, |u1, are expected)",
            a.dtype
        )));
    }
    let [h, w, 3] = a.shape[..] else {
        return Err(bad(format!(
            "{what}: shape {:?} (H × W × 3 is expected)",
            a.shape
        )));
    };
    if h > MAX_FRAME_SIDE || w > MAX_FRAME_SIDE || a.data.len() != h * w * 3 {
        return Err(bad(format!(
            "{what}: {} bytes for shape {:?} (sides up to {MAX_FRAME_SIDE})",
            a.data.len(),
            a.shape
        )));
    }
    Ok(Frame {
        height: h,
        width: w,
        rgb: a.data.to_vec(),
    })
}

fn state(value: &Value) -> Result<Vec<f32>> {
    let a = array(value, STATE)?;
    if a.shape.len() != 1 {
        return Err(bad(format!(
            "{STATE}: shape {:?} (a vector is expected)",
            a.shape
        )));
    }
    let n = a.shape[0];
    let values: Vec<f32> = match a.dtype {
        "<f4" if a.data.len() == 4 * n => a
            .data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        "<f8" if a.data.len() == 8 * n => a
            .data
            .chunks_exact(8)
            .map(|b| {
                let mut bytes = [0u8; 8];
                bytes.copy_from_slice(b);
                f64::from_le_bytes(bytes) as f32
            })
            .collect(),
        "<f4" | "<f8" => {
            return Err(bad(format!(
                "{STATE}: {} bytes for {n} values of {}",
                a.data.len(),
                a.dtype
            )))
        }
        other => {
            return Err(bad(format!(
                "{STATE}: dtype {other} (float32 <f4 or float64 <f8 are expected)"
            )))
        }
    };
    Ok(values)
}

/// Decodes one request.
pub fn decode_observation(bytes: &[u8]) -> Result<Observation> {
    let mut reader = bytes;
    let value = rmpv::decode::read_value_with_max_depth(&mut reader, MAX_DEPTH)
        .map_err(|e| bad(format!("not a msgpack message: {e}")))?;
    if !reader.is_empty() {
        return Err(bad(format!(
            "{} bytes after the msgpack message",
            reader.len()
        )));
    }
    let Value::Map(map) = value else {
        return Err(bad("the message is not a msgpack map"));
    };
    let required = |name: &str| field(&map, name).ok_or_else(|| bad(format!("missing key {name}")));
    let prompt = match required(PROMPT)? {
        Value::String(s) => s
            .as_str()
            .ok_or_else(|| bad(format!("{PROMPT}: not UTF-8")))?
            .to_string(),
        _ => return Err(bad(format!("{PROMPT}: not a string"))),
    };
    Ok(Observation {
        image: frame(required(IMAGE)?, IMAGE)?,
        wrist_image: field(&map, WRIST_IMAGE)
            .map(|v| frame(v, WRIST_IMAGE))
            .transpose()?,
        state: field(&map, STATE).map(state).transpose()?,
        prompt,
    })
}

fn bin(text: &str) -> Value {
    Value::Binary(text.as_bytes().to_vec())
}

/// The reply to one request: the chunk as a `[K, action_dim]` float32 array, and the server's time.
pub fn encode_actions(actions: &ActionChunk, infer_ms: f64) -> Vec<u8> {
    let data: Vec<u8> = actions
        .values
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let array = Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from("<f4")),
        (
            bin("shape"),
            Value::Array(vec![
                Value::from(actions.chunk as u64),
                Value::from(actions.action_dim as u64),
            ]),
        ),
    ]);
    let reply = Value::Map(vec![
        (Value::from("actions"), array),
        (
            Value::from("server_timing"),
            Value::Map(vec![(Value::from("infer_ms"), Value::from(infer_ms))]),
        ),
    ]);
    encode(&reply)
}

/// A JSON value as msgpack (the metadata sent when a client connects).
pub fn encode_json(value: &serde_json::Value) -> Vec<u8> {
    fn convert(value: &serde_json::Value) -> Value {
        match value {
            serde_json::Value::Null => Value::Nil,
            serde_json::Value::Bool(b) => Value::Boolean(*b),
            serde_json::Value::Number(n) => match (n.as_u64(), n.as_i64(), n.as_f64()) {
                (Some(u), _, _) => Value::from(u),
                (None, Some(i), _) => Value::from(i),
                (_, _, f) => Value::from(f.unwrap_or(f64::NAN)),
            },
            serde_json::Value::String(s) => Value::from(s.as_str()),
            serde_json::Value::Array(items) => Value::Array(items.iter().map(convert).collect()),
            serde_json::Value::Object(map) => Value::Map(
                map.iter()
                    .map(|(k, v)| (Value::from(k.as_str()), convert(v)))
                    .collect(),
            ),
        }
    }
    encode(&convert(value))
}

fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, value);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ndarray(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(data)),
            (bin("dtype"), Value::from(dtype)),
            (
                bin("shape"),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    fn request(entries: Vec<(&str, Value)>) -> Vec<u8> {
        encode(&Value::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::from(k), v))
                .collect(),
        ))
    }

    #[test]
    fn an_observation_round_trips_and_each_defect_is_named() {
        let image = ndarray("|u1", &[2, 3, 3], (0..18).collect());
        let state = ndarray(
            "<f8",
            &[2],
            [1.5f64, -2.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        );
        let good = request(vec![
            (IMAGE, image.clone()),
            (STATE, state),
            (PROMPT, Value::from("pick it up")),
        ]);
        let observation = decode_observation(&good).unwrap();
        assert_eq!((observation.image.height, observation.image.width), (2, 3));
        assert_eq!(observation.image.rgb, (0..18).collect::<Vec<u8>>());
        assert_eq!(observation.state, Some(vec![1.5, -2.0]));
        assert_eq!(observation.wrist_image, None);

        let cases = [
            (request(vec![(IMAGE, image.clone())]), "missing key prompt"),
            (
                request(vec![
                    (IMAGE, ndarray("<f4", &[2, 3, 3], vec![0; 72])),
                    (PROMPT, Value::from("x")),
                ]),
                "dtype <f4",
            ),
            (
                request(vec![
                    (IMAGE, ndarray("|u1", &[2, 3, 4], vec![0; 24])),
                    (PROMPT, Value::from("x")),
                ]),
                "H × W × 3",
            ),
            (
                request(vec![
                    (IMAGE, ndarray("|u1", &[2, 3, 3], vec![0; 17])),
                    (PROMPT, Value::from("x")),
                ]),
                "17 bytes",
            ),
            (b"\x81\xa1".to_vec(), "not a msgpack message"),
            (b"\x90".to_vec(), "not a msgpack map"),
        ];
        for (bytes, expected) in cases {
            let err = decode_observation(&bytes).unwrap_err().to_string();
            assert!(err.contains(expected), "{err} should say {expected}");
        }
    }

    #[test]
    fn the_reply_is_a_float32_array_of_the_chunk() {
        let chunk = ActionChunk {
            chunk: 2,
            action_dim: 3,
            values: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.5],
        };
        let bytes = encode_actions(&chunk, 1.0);
        let value = rmpv::decode::read_value(&mut bytes.as_slice()).unwrap();
        let Value::Map(map) = value else { panic!() };
        let a = array(field(&map, "actions").unwrap(), "actions").unwrap();
        assert_eq!((a.dtype, a.shape.clone()), ("<f4", vec![2, 3]));
        assert_eq!(&a.data[20..24], &5.5f32.to_le_bytes());
    }
}
