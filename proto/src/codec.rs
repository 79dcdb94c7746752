//! The codec every generated server and client uses: prost's, except that a message that is
//! not valid protobuf is answered INVALID_ARGUMENT (the proto's promise for a malformed
//! input) rather than tonic's INTERNAL, with a fixed message that names no Rust type, and
//! that a request whose repeated fields hold more entries than the contract allows
//! ([`crate::repeated`]), or whose 32-bit field holds a wider varint ([`crate::widths`]), is
//! refused before it is decoded ([`check_request`]).
//!
//! Only decoding of a complete message is ours to decide. tonic itself answers before the
//! codec sees anything when the gRPC framing is broken (a compressed flag without
//! compression, a frame over the decode limit: INTERNAL / UNIMPLEMENTED / OUT_OF_RANGE as
//! tonic chooses; `stance serve` refuses a frame over its limit itself, with
//! RESOURCE_EXHAUSTED, before tonic's decoder sees it).

use std::marker::PhantomData;

use prost::Message;
use prost::bytes::Buf;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstCodec, ProstDecoder, ProstEncoder};

use crate::{repeated, widths};

/// What a request that is not valid protobuf is answered (INVALID_ARGUMENT), over gRPC and
/// frames alike.
pub const MALFORMED_REQUEST: &str =
    "the request is not a valid protobuf encoding of this method's request message";

/// The wire checks of an encoded request `R` before it is decoded (over gRPC and frames
/// alike): its repeated fields' bounds, then its 32-bit fields' widths; INVALID_ARGUMENT
/// naming the field.
pub fn check_request<R: 'static>(encoded: &[u8]) -> Result<(), Status> {
    repeated::check::<R>(encoded)?;
    widths::check::<R>(encoded)
}

/// prost's codec with malformed messages answered INVALID_ARGUMENT.
#[derive(Debug, Clone)]
pub struct StrictCodec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for StrictCodec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> Codec for StrictCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = StrictDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::raw_encoder(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        StrictDecoder(ProstDecoder::new(BufferSettings::default()))
    }
}

/// prost's decoder, its errors answered INVALID_ARGUMENT.
#[derive(Debug)]
pub struct StrictDecoder<U>(ProstDecoder<U>);

impl<U: Message + Default + 'static> Decoder for StrictDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        check_request::<U>(buf.chunk())?;
        self.0
            .decode(buf)
            .map_err(|_| Status::invalid_argument(MALFORMED_REQUEST))
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.0.buffer_settings()
    }
}
