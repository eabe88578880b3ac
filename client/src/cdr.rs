//! CDR (little-endian, XCDR1 plain) encoding of the two ROS 2 messages a base needs, as
//! zenoh-bridge-ros2dds carries them: `geometry_msgs/msg/Twist` on `cmd_vel` and
//! `nav_msgs/msg/Odometry` on `odom`.

/// CDR encapsulation header: plain CDR, little endian.
const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Errors of decoding CDR.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CdrError {
    #[error("CDR message is {len} bytes, too short for {what}")]
    Short { len: usize, what: &'static str },
    #[error("unsupported CDR encapsulation {0:02x?} (little-endian plain CDR expected)")]
    Encapsulation([u8; 4]),
}

/// `geometry_msgs/Twist`: linear x (m/s) and angular z (rad/s); the rest zero.
pub fn encode_twist(linear_x: f64, angular_z: f64) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + 48);
    out.extend_from_slice(&CDR_LE);
    for v in [linear_x, 0.0, 0.0, 0.0, 0.0, angular_z] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Reads CDR primitives with alignment relative to the end of the encapsulation header.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8]) -> Result<Self, CdrError> {
        let head: [u8; 4] =
            buf.get(..4)
                .and_then(|h| h.try_into().ok())
                .ok_or(CdrError::Short {
                    len: buf.len(),
                    what: "the header",
                })?;
        if head != CDR_LE {
            return Err(CdrError::Encapsulation(head));
        }
        Ok(Self {
            buf: &buf[4..],
            pos: 0,
        })
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        let s = self
            .buf
            .get(self.pos..self.pos + n)
            .ok_or(CdrError::Short {
                len: self.buf.len() + 4,
                what,
            })?;
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        self.align(4);
        let b = self.take(4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        self.align(8);
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_le_bytes(a))
    }

    fn string(&mut self, what: &'static str) -> Result<(), CdrError> {
        let n = self.u32(what)? as usize;
        self.take(n, what)?;
        Ok(())
    }
}

/// The planar pose and velocity of a `nav_msgs/Odometry`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry2 {
    pub stamp_s: f64,
    pub x: f64,
    pub y: f64,
    /// Yaw from the orientation quaternion, radians.
    pub theta: f64,
    pub linear_x: f64,
    pub angular_z: f64,
}

/// Decodes `nav_msgs/Odometry` (header, child_frame_id, pose with covariance, twist with
/// covariance) to its planar part.
pub fn decode_odometry(buf: &[u8]) -> Result<Odometry2, CdrError> {
    let mut r = Reader::new(buf)?;
    let sec = r.u32("header.stamp.sec")? as i32;
    let nsec = r.u32("header.stamp.nanosec")?;
    r.string("header.frame_id")?;
    r.string("child_frame_id")?;
    let x = r.f64("pose.position.x")?;
    let y = r.f64("pose.position.y")?;
    let _z = r.f64("pose.position.z")?;
    let (qx, qy, qz, qw) = (r.f64("q.x")?, r.f64("q.y")?, r.f64("q.z")?, r.f64("q.w")?);
    for _ in 0..36 {
        r.f64("pose.covariance")?;
    }
    let linear_x = r.f64("twist.linear.x")?;
    let _ = (
        r.f64("twist.linear.y")?,
        r.f64("twist.linear.z")?,
        r.f64("twist.angular.x")?,
        r.f64("twist.angular.y")?,
    );
    let angular_z = r.f64("twist.angular.z")?;
    let theta = (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz));
    Ok(Odometry2 {
        stamp_s: f64::from(sec) + f64::from(nsec) * 1e-9,
        x,
        y,
        theta,
        linear_x,
        angular_z,
    })
}

/// `nav_msgs/Odometry` as a ROS 2 publisher writes it: stamp (seconds), frame "odom", child
/// "base_link", planar pose (yaw as a quaternion about z), forward and turn speeds, zero
/// covariances. For simulated bases and tests that stand in for a ROS 2 base.
pub fn encode_odometry(stamp_s: f64, x: f64, y: f64, yaw: f64, v: f64, w: f64) -> Vec<u8> {
    let mut b = CDR_LE.to_vec();
    // Alignment counts from the end of the encapsulation header.
    let pad = |b: &mut Vec<u8>, n: usize| {
        while !(b.len() - CDR_LE.len()).is_multiple_of(n) {
            b.push(0);
        }
    };
    let sec = stamp_s.floor();
    b.extend_from_slice(&(sec as i32).to_le_bytes());
    b.extend_from_slice(&(((stamp_s - sec) * 1e9).round() as u32).to_le_bytes());
    for s in ["odom", "base_link"] {
        pad(&mut b, 4);
        b.extend_from_slice(&(s.len() as u32 + 1).to_le_bytes());
        b.extend_from_slice(s.as_bytes());
        b.push(0);
    }
    let (qz, qw) = ((yaw / 2.0).sin(), (yaw / 2.0).cos());
    let mut doubles = vec![x, y, 0.0, 0.0, 0.0, qz, qw];
    doubles.extend(std::iter::repeat_n(0.0, 36));
    doubles.extend([v, 0.0, 0.0, 0.0, 0.0, w]);
    doubles.extend(std::iter::repeat_n(0.0, 36));
    for d in doubles {
        pad(&mut b, 8);
        b.extend_from_slice(&d.to_le_bytes());
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn twist_matches_known_bytes() {
        // Twist{linear: {x: 0.5}, angular: {z: -0.25}}: header, then six aligned f64.
        let b = encode_twist(0.5, -0.25);
        let mut expected = vec![0x00, 0x01, 0x00, 0x00];
        expected.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0xe0, 0x3f]); // 0.5
        expected.extend_from_slice(&[0; 32]);
        expected.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0xd0, 0xbf]); // -0.25
        assert_eq!(b, expected);
        assert_eq!(b.len(), 52);
    }

    #[test]
    fn odometry_round_trip_and_errors() -> Result<(), CdrError> {
        let o = decode_odometry(&encode_odometry(12.5, 1.5, -0.25, 0.7, 0.3, -0.1))?;
        assert!((o.x - 1.5).abs() < 1e-12 && (o.y + 0.25).abs() < 1e-12);
        assert!((o.theta - 0.7).abs() < 1e-12);
        assert!((o.linear_x - 0.3).abs() < 1e-12 && (o.angular_z + 0.1).abs() < 1e-12);
        assert!((o.stamp_s - 12.5).abs() < 1e-9);
        let b = encode_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!(matches!(
            decode_odometry(&b[..100]),
            Err(CdrError::Short { .. })
        ));
        assert!(matches!(
            decode_odometry(&[0, 0, 0, 0, 1]),
            Err(CdrError::Encapsulation(_))
        ));
        Ok(())
    }
}
