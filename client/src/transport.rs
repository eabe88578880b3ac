//! How frames reach the service: behind [`Transport`], so the agent's loop does not care.
//! [`GrpcTransport`] streams over `Perception.Stream`.

use std::future::Future;
use std::pin::Pin;
use stereonav_proto::pb;
use stereonav_proto::pb::perception_client::PerceptionClient;
use tokio::sync::mpsc;

/// An open link: frames out (one waits at most), results in. The results channel closes
/// when the connection drops.
#[derive(Debug)]
pub struct Link {
    pub frames: mpsc::Sender<pb::StereoFrame>,
    pub results: mpsc::Receiver<Result<pb::FrameResult, String>>,
}

/// A way to open a [`Link`] to the service.
pub trait Transport: Send + Sync {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>>;
}

/// gRPC, `http://host:port`.
#[derive(Debug, Clone)]
pub struct GrpcTransport {
    pub url: String,
}

/// Results buffered from the service before the loop reads them.
const RESULT_BUFFER: usize = 4;

impl Transport for GrpcTransport {
    fn open(&self) -> Pin<Box<dyn Future<Output = anyhow::Result<Link>> + Send + '_>> {
        Box::pin(async move {
            let mut client = PerceptionClient::connect(self.url.clone())
                .await?
                .max_decoding_message_size(64 << 20)
                .max_encoding_message_size(64 << 20);
            let (ftx, frx) = mpsc::channel(1);
            let (rtx, rrx) = mpsc::channel(RESULT_BUFFER);
            let mut stream = client
                .stream(tokio_stream::wrappers::ReceiverStream::new(frx))
                .await?
                .into_inner();
            tokio::spawn(async move {
                loop {
                    match stream.message().await {
                        Ok(Some(r)) => {
                            if rtx.send(Ok(r)).await.is_err() {
                                break;
                            }
                        }
                        Ok(None) => break,
                        Err(status) if status.code() == tonic::Code::InvalidArgument => {
                            // The service rejected one frame; the stream goes on.
                            let _ = rtx.send(Err(status.message().to_owned())).await;
                        }
                        Err(_) => break,
                    }
                }
            });
            Ok(Link {
                frames: ftx,
                results: rrx,
            })
        })
    }
}
