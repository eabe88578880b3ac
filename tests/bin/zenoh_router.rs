//! A Zenoh router for the fleet tests, where no `zenohd` is installed: the zenoh crate's
//! own router (the routing zenohd runs, without its plugins and storages).
//!
//! `zenoh-router --listen tcp/127.0.0.1:PORT [--lease-ms MS]`; runs until killed.

fn main() -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value_of = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let listen = value_of("--listen").ok_or("give --listen tcp/HOST:PORT")?;
    let mut config = zenoh::Config::default();
    config.insert_json5("mode", "\"router\"")?;
    config.insert_json5("listen/endpoints", &serde_json::to_string(&[&listen])?)?;
    config.insert_json5("scouting/multicast/enabled", "false")?;
    if let Some(lease) = value_of("--lease-ms") {
        let ms: u64 = lease.parse()?;
        config.insert_json5("transport/link/tx/lease", &ms.to_string())?;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        let _session = zenoh::open(config).await?;
        eprintln!("zenoh-router: listening on {listen}");
        std::future::pending::<()>().await;
        Ok(())
    })
}
