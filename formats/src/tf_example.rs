//! `tf.train.Example` protocol buffers (the records of RLDS / TFDS files), decoded by hand: the schema is
//! three small messages, so a protobuf code generator would add more than it saves.
//!
//! Example { features: Features = 1 }; Features { feature: map<string, Feature> = 1 };
//! Feature { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3 } };
//! each list is `repeated … value = 1` (floats and ints packed or not; both are read).

use std::collections::BTreeMap;

use crate::protobuf_wire::{each_message, Reader};

/// One feature's values.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    Bytes(Vec<Vec<u8>>),
    Floats(Vec<f32>),
    Ints(Vec<i64>),
}

/// A decoded `tf.train.Example`: feature name → values.
pub type Example = BTreeMap<String, Values>;

fn bytes_list(bytes: &[u8]) -> Result<Values, String> {
    let mut values = Vec::new();
    each_message(bytes, 1, |v| {
        values.push(v.to_vec());
        Ok(())
    })?;
    Ok(Values::Bytes(values))
}

fn float_list(bytes: &[u8]) -> Result<Values, String> {
    let mut values = Vec::new();
    let mut reader = Reader::new(bytes);
    while !reader.done() {
        match reader.key()? {
            (1, 2) => {
                let packed = reader.length_delimited()?;
                if packed.len() % 4 != 0 {
                    return Err("a packed float list is not a whole number of floats".into());
                }
                values.extend(
                    packed
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
                );
            }
            (1, 5) => {
                let c = reader.take(4)?;
                values.push(f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
            }
            (_, wire) => reader.skip(wire)?,
        }
    }
    Ok(Values::Floats(values))
}

fn int64_list(bytes: &[u8]) -> Result<Values, String> {
    let mut values = Vec::new();
    let mut reader = Reader::new(bytes);
    while !reader.done() {
        match reader.key()? {
            (1, 2) => {
                let mut packed = Reader::new(reader.length_delimited()?);
                while !packed.done() {
                    values.push(packed.varint()? as i64);
                }
            }
            (1, 0) => values.push(reader.varint()? as i64),
            (_, wire) => reader.skip(wire)?,
        }
    }
    Ok(Values::Ints(values))
}

fn feature(bytes: &[u8]) -> Result<Values, String> {
    let mut reader = Reader::new(bytes);
    let mut found = None;
    while !reader.done() {
        let (number, wire) = reader.key()?;
        match (number, wire) {
            (1, 2) => found = Some(bytes_list(reader.length_delimited()?)?),
            (2, 2) => found = Some(float_list(reader.length_delimited()?)?),
            (3, 2) => found = Some(int64_list(reader.length_delimited()?)?),
            _ => reader.skip(wire)?,
        }
    }
    // An empty Feature (no list set) holds no values; treat it as an empty byte list.
    Ok(found.unwrap_or(Values::Bytes(Vec::new())))
}

/// Decodes a serialized `tf.train.Example`.
pub fn decode(bytes: &[u8]) -> Result<Example, String> {
    let mut example = Example::new();
    each_message(bytes, 1, |features| {
        each_message(features, 1, |entry| {
            let (mut key, mut value) = (None, None);
            let mut reader = Reader::new(entry);
            while !reader.done() {
                match reader.key()? {
                    (1, 2) => {
                        let raw = reader.length_delimited()?;
                        key = Some(
                            String::from_utf8(raw.to_vec())
                                .map_err(|_| "a feature name is not UTF-8")?,
                        );
                    }
                    (2, 2) => value = Some(feature(reader.length_delimited()?)?),
                    (_, wire) => reader.skip(wire)?,
                }
            }
            let key = key.ok_or("a feature map entry without a name")?;
            example.insert(key, value.unwrap_or(Values::Bytes(Vec::new())));
            Ok(())
        })
    })?;
    Ok(example)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_built_example_decodes() {
        // Example{features{feature{"a": float_list{1.5, -2 packed}}, feature{"b": int64_list{3 unpacked}}}}
        let floats = [1.5f32, -2.0];
        let packed: Vec<u8> = floats.iter().flat_map(|f| f.to_le_bytes()).collect();
        let float_list = [&[0x0A, packed.len() as u8][..], &packed].concat();
        let feature_a = [&[0x12, float_list.len() as u8][..], &float_list].concat();
        let entry_a = [
            &[0x0A, 1, b'a', 0x12, feature_a.len() as u8][..],
            &feature_a,
        ]
        .concat();
        let feature_b = [0x1A, 2, 0x08, 3];
        let entry_b = [
            &[0x0A, 1, b'b', 0x12, feature_b.len() as u8][..],
            &feature_b,
        ]
        .concat();
        let features = [
            &[0x0A, entry_a.len() as u8][..],
            &entry_a,
            &[0x0A, entry_b.len() as u8],
            &entry_b,
        ]
        .concat();
        let example = [&[0x0A, features.len() as u8][..], &features].concat();
        let decoded = decode(&example).unwrap();
        assert_eq!(decoded["a"], Values::Floats(vec![1.5, -2.0]));
        assert_eq!(decoded["b"], Values::Ints(vec![3]));
        assert!(
            decode(&example[..example.len() - 2]).is_err(),
            "a cut message is an error"
        );
    }
}
