//! Snapshot integrity: every snapshot this server hands out carries a keyed BLAKE3 tag
//! over its robot and bytes, under a key drawn at random when the server starts, so that
//! Restore accepts only bytes this server process produced, unaltered.
//!
//! BLAKE3's keyed mode is a MAC by design (a PRF under a 256-bit key); the `blake3` crate is
//! the reference implementation, maintained by the algorithm's authors, and comparing two
//! `blake3::Hash` values is constant-time.

use stance_proto::v1 as pb;
use tonic::Status;

/// Bytes of the tag in front of a sealed snapshot.
const TAG_LEN: usize = blake3::OUT_LEN;

/// Seals and opens snapshots under one server's key.
#[derive(Clone)]
pub struct Sealer {
    key: [u8; blake3::KEY_LEN],
}

impl Sealer {
    /// A sealer with a fresh key from the operating system's random source.
    pub fn random() -> Result<Self, getrandom::Error> {
        let mut key = [0u8; blake3::KEY_LEN];
        getrandom::fill(&mut key)?;
        Ok(Self { key })
    }

    fn tag(&self, robot: pb::Robot, body: &[u8]) -> blake3::Hash {
        let mut hasher = blake3::Hasher::new_keyed(&self.key);
        hasher.update(&(robot as i32).to_le_bytes());
        hasher.update(body);
        hasher.finalize()
    }

    /// `tag || body`: the bytes a client receives.
    pub fn seal(&self, robot: pb::Robot, body: &[u8]) -> Vec<u8> {
        let mut sealed = Vec::with_capacity(TAG_LEN + body.len());
        sealed.extend_from_slice(self.tag(robot, body).as_bytes());
        sealed.extend_from_slice(body);
        sealed
    }

    /// The body of `sealed` if its tag is this server's for a snapshot of `robot`;
    /// otherwise INVALID_ARGUMENT naming `state`.
    pub fn open<'a>(&self, robot: pb::Robot, sealed: &'a [u8]) -> Result<&'a [u8], Status> {
        let refused = || {
            Status::invalid_argument(format!(
                "state: not a snapshot this server made of a {} environment (snapshots carry a \
                 tag under a key drawn when the server started: they restore only on the \
                 server that made them, unaltered, into a batch of the same robot)",
                crate::served::robot_of(if robot == pb::Robot::Biped { 2 } else { 1 }).1
            ))
        };
        if sealed.len() < TAG_LEN {
            return Err(refused());
        }
        let (tag, body) = sealed.split_at(TAG_LEN);
        let tag: [u8; TAG_LEN] = tag.try_into().map_err(|_| refused())?;
        // `Hash` equality is constant-time.
        if blake3::Hash::from(tag) == self.tag(robot, body) {
            Ok(body)
        } else {
            Err(refused())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_untouched_bytes_of_the_same_robot_and_server_open() {
        let sealer = Sealer::random().unwrap();
        let body = b"{\"env\":1}";
        let sealed = sealer.seal(pb::Robot::Hopper, body);
        assert_eq!(sealer.open(pb::Robot::Hopper, &sealed).unwrap(), body);
        assert!(sealer.open(pb::Robot::Biped, &sealed).is_err());
        for i in 0..sealed.len() {
            let mut flipped = sealed.clone();
            flipped[i] ^= 1;
            assert!(
                sealer.open(pb::Robot::Hopper, &flipped).is_err(),
                "byte {i}"
            );
        }
        for cut in 0..sealed.len() {
            assert!(sealer.open(pb::Robot::Hopper, &sealed[..cut]).is_err());
        }
        let other = Sealer::random().unwrap();
        let err = other.open(pb::Robot::Hopper, &sealed).unwrap_err();
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(err.message().starts_with("state:"));
    }
}
