//! The ROS 2 messages the MCAP reader uses, decoded from CDR (the DDS wire format ROS 2 bags store): a
//! 4-byte encapsulation header (`00 01` little-endian, `00 00` big-endian), then the fields in order, each
//! aligned to its own size counted from the end of the header; strings are a u32 length (with the closing
//! NUL) and the bytes; sequences a u32 count and the elements.

pub struct Cdr<'a> {
    bytes: &'a [u8],
    at: usize,
    little: bool,
}

type Decoded<T> = Result<T, String>;

impl<'a> Cdr<'a> {
    pub fn new(bytes: &'a [u8]) -> Decoded<Self> {
        let little = match bytes.get(..4) {
            Some([0, 1, _, _]) => true,
            Some([0, 0, _, _]) => false,
            _ => return Err("not a CDR message (no encapsulation header)".into()),
        };
        Ok(Cdr {
            bytes: &bytes[4..],
            at: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, align: usize) -> Decoded<&'a [u8]> {
        self.at = self.at.div_ceil(align) * align;
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or("the message ends early")?;
        let slice = &self.bytes[self.at..end];
        self.at = end;
        Ok(slice)
    }

    pub fn u8(&mut self) -> Decoded<u8> {
        Ok(self.take(1, 1)?[0])
    }

    pub fn u32(&mut self) -> Decoded<u32> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().map_err(|_| "bad u32")?;
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    pub fn i32(&mut self) -> Decoded<i32> {
        self.u32().map(|v| v as i32)
    }

    pub fn f64(&mut self) -> Decoded<f64> {
        let b: [u8; 8] = self.take(8, 8)?.try_into().map_err(|_| "bad f64")?;
        Ok(if self.little {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    fn count(&mut self) -> Decoded<usize> {
        let n = self.u32()? as usize;
        if n > self.bytes.len() {
            return Err(format!(
                "a sequence of {n} elements in a {}-byte message",
                self.bytes.len()
            ));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Decoded<String> {
        let n = self.count()?;
        let raw = self.take(n, 1)?;
        let text = raw.strip_suffix(&[0]).unwrap_or(raw);
        String::from_utf8(text.to_vec()).map_err(|_| "a string is not UTF-8".into())
    }

    pub fn bytes(&mut self) -> Decoded<&'a [u8]> {
        let n = self.count()?;
        self.take(n, 1)
    }

    pub fn f64s(&mut self) -> Decoded<Vec<f64>> {
        let n = self.count()?;
        (0..n).map(|_| self.f64()).collect()
    }

    /// `std_msgs/Header`: the stamp in nanoseconds (the frame id is skipped).
    pub fn header(&mut self) -> Decoded<i64> {
        let sec = self.i32()?;
        let nanosec = self.u32()?;
        self.string()?;
        Ok(i64::from(sec) * 1_000_000_000 + i64::from(nanosec))
    }
}

/// `sensor_msgs/msg/Image` as RGB rows (the encodings `raw_to_rgb` reads), and its (height, width).
pub fn image(data: &[u8]) -> Decoded<(Vec<u8>, usize, usize)> {
    let mut cdr = Cdr::new(data)?;
    cdr.header()?;
    let (height, width) = (cdr.u32()? as usize, cdr.u32()? as usize);
    let encoding = cdr.string()?;
    let _big_endian = cdr.u8()?;
    let step = cdr.u32()? as usize;
    let pixels = cdr.bytes()?;
    let rgb = crate::pixels::raw_to_rgb(&encoding, pixels, height, width, step)?;
    Ok((rgb, height, width))
}

/// `sensor_msgs/msg/CompressedImage`: its encoded bytes (PNG or JPEG).
pub fn compressed_image(data: &[u8]) -> Decoded<Vec<u8>> {
    let mut cdr = Cdr::new(data)?;
    cdr.header()?;
    cdr.string()?;
    Ok(cdr.bytes()?.to_vec())
}

/// `sensor_msgs/msg/JointState`: its positions.
pub fn joint_positions(data: &[u8]) -> Decoded<Vec<f64>> {
    let mut cdr = Cdr::new(data)?;
    cdr.header()?;
    let names = cdr.count()?;
    for _ in 0..names {
        cdr.string()?;
    }
    cdr.f64s()
}

/// `std_msgs/msg/String`.
pub fn string(data: &[u8]) -> Decoded<String> {
    Cdr::new(data)?.string()
}
