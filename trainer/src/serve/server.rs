//! The websocket server of `train serve`: openpi's `WebsocketClientPolicy` connects, receives the server's
//! metadata (a msgpack map), then sends observations and receives action chunks. One thread per
//! connection; the model is shared behind a mutex (a CPU forward pass already uses every core). A request
//! the policy cannot take is answered with a text message (openpi's client raises it as an error) and
//! the connection keeps serving.

use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Instant;

use tungstenite::protocol::WebSocketConfig;
use tungstenite::{Error as WsError, Message};

use super::policy::Policy;
use super::protocol::{decode_observation, encode_actions, encode_json};
use crate::error::{Result, TrainError};

/// Largest request accepted: two 4096² frames and change.
const MAX_MESSAGE_BYTES: usize = 128 << 20;

/// A running server; dropping it (or [`ServerHandle::stop`]) stops accepting connections.
pub struct ServerHandle {
    address: SocketAddr,
    stop: Arc<AtomicBool>,
    acceptor: Option<JoinHandle<()>>,
}

impl ServerHandle {
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Serves until the process ends.
    pub fn wait(mut self) {
        if let Some(acceptor) = self.acceptor.take() {
            let _ = acceptor.join();
        }
    }

    pub fn stop(mut self) {
        self.shut_down();
    }

    fn shut_down(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        // Wake the blocking accept so it sees the flag.
        let _ = TcpStream::connect(self.address);
        if let Some(acceptor) = self.acceptor.take() {
            let _ = acceptor.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        if self.acceptor.is_some() {
            self.shut_down();
        }
    }
}

/// What a client learns on connecting: the run, the checkpoint, the shapes and the preprocessing.
pub fn metadata(policy: &Policy) -> serde_json::Value {
    let record = policy.record();
    let manifest = &record.manifest;
    let (dir, step) = policy.checkpoint();
    serde_json::json!({
        "server": "deltavla train serve",
        "version": env!("CARGO_PKG_VERSION"),
        "checkpoint": dir.display().to_string(),
        "checkpoint_step": step,
        "chunk": manifest.data.chunk,
        "action_dim": record.action_dim,
        "state_dim": record.state_dim,
        "image_size": manifest.data.image_size,
        "frame_size": record.frame_size,
        "wrist_camera": manifest.model.wrist_camera,
        "proprioception": manifest.model.proprioception,
        "frames": policy.frames(),
        "preprocessing": preprocessing(policy),
    })
}

/// The preprocessing in words, for the startup log and the metadata.
pub fn preprocessing(policy: &Policy) -> String {
    let record = policy.record();
    let size = record.manifest.data.image_size;
    let turn = match policy.frames() {
        super::FrameOrientation::LiberoSim => "turned 180° by deltavla_core::orientation::rotate_180 (as prep turns raw LIBERO HDF5 frames), ",
        super::FrameOrientation::Upright => "taken as upright (--frames upright), ",
    };
    let resize = match crate::context::frame_size_of(&record.manifest).resize {
        crate::data::FrameResize::Bilinear => "the training loader's bilinear resize_planar_u8",
        crate::data::FrameResize::PillowBicubic => {
            "OpenVLA's processor resize (Pillow BICUBIC), as the training loader does"
        }
    };
    format!(
        "frames {turn}resized to {size}×{size} by {resize} and scaled by its scale_frame (the shards' frames are {}×{}; the simulator should render at that size)",
        record.frame_size[0], record.frame_size[1]
    )
}

/// Binds `address` and serves `policy` on a background thread.
pub fn start(policy: Arc<Mutex<Policy>>, address: &str) -> Result<ServerHandle> {
    let listener = TcpListener::bind(address)
        .map_err(|e| TrainError::io(format!("listen address {address}"), e))?;
    let bound = listener
        .local_addr()
        .map_err(|e| TrainError::io(format!("listen address {address}"), e))?;
    let hello = {
        let guard = policy
            .lock()
            .map_err(|_| TrainError::Device("the policy lock is poisoned".into()))?;
        encode_json(&metadata(&guard))
    };
    let stop = Arc::new(AtomicBool::new(false));
    let stopping = Arc::clone(&stop);
    let acceptor = std::thread::spawn(move || {
        for stream in listener.incoming() {
            if stopping.load(Ordering::SeqCst) {
                break;
            }
            let Ok(stream) = stream else { continue };
            let (policy, hello) = (Arc::clone(&policy), hello.clone());
            std::thread::spawn(move || {
                let peer = stream
                    .peer_addr()
                    .map(|a| a.to_string())
                    .unwrap_or_else(|_| "?".into());
                if let Err(e) = connection(stream, &policy, hello) {
                    tracing::warn!("connection from {peer}: {e}");
                }
            });
        }
    });
    Ok(ServerHandle {
        address: bound,
        stop,
        acceptor: Some(acceptor),
    })
}

fn connection(stream: TcpStream, policy: &Mutex<Policy>, hello: Vec<u8>) -> Result<(), WsError> {
    let peer = stream.peer_addr().ok();
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_MESSAGE_BYTES))
        .max_frame_size(Some(MAX_MESSAGE_BYTES));
    let mut socket =
        tungstenite::accept_with_config(stream, Some(config)).map_err(|e| match e {
            tungstenite::HandshakeError::Failure(e) => e,
            tungstenite::HandshakeError::Interrupted(_) => WsError::ConnectionClosed,
        })?;
    socket.send(Message::binary(hello))?;
    let (mut requests, mut errors, mut infer_seconds) = (0usize, 0usize, 0f64);
    loop {
        let message = match socket.read() {
            Ok(m) => m,
            Err(WsError::ConnectionClosed | WsError::AlreadyClosed) => break,
            Err(WsError::Protocol(
                tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
            )) => break,
            Err(e) => return Err(e),
        };
        let bytes = match message {
            Message::Binary(bytes) => bytes,
            Message::Close(_) => break,
            Message::Text(_) => {
                errors += 1;
                socket.send(Message::text(
                    "bad request: a text message; send the observation as a binary msgpack map",
                ))?;
                continue;
            }
            // Pings are answered by tungstenite itself.
            _ => continue,
        };
        let started = Instant::now();
        let answer = decode_observation(&bytes).and_then(|observation| {
            let guard = policy
                .lock()
                .map_err(|_| TrainError::Device("the policy lock is poisoned".into()))?;
            guard.act(&observation)
        });
        let seconds = started.elapsed().as_secs_f64();
        match answer {
            Ok(actions) => {
                requests += 1;
                infer_seconds += seconds;
                socket.send(Message::binary(encode_actions(&actions, 1e3 * seconds)))?;
            }
            Err(e) => {
                errors += 1;
                if !matches!(e, TrainError::Request(_)) {
                    tracing::error!("inference failed: {e}");
                }
                socket.send(Message::text(e.to_string()))?;
            }
        }
    }
    tracing::info!(
        "connection from {}: {requests} chunks ({:.1} ms each on average), {errors} error replies",
        peer.map(|p| p.to_string()).unwrap_or_else(|| "?".into()),
        1e3 * infer_seconds / requests.max(1) as f64
    );
    Ok(())
}
