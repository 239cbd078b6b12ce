//! `vrwcal ports`: the serial ports of this machine, with USB vendor/product where known (the
//! `serialport` crate; without libudev it reads /sys/class/tty, so no system package is needed).

use serialport::SerialPortType;

/// Arguments of `vrwcal ports`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Print one JSON array on stdout.
    #[arg(long)]
    pub json: bool,
}

/// One serial port.
#[derive(Debug, serde::Serialize)]
pub struct PortInfo {
    /// Device path (give it to `--connect serial:PATH:BAUD`).
    pub device: String,
    /// usb, pci, bluetooth or unknown.
    pub kind: &'static str,
    /// USB vendor id (hex).
    pub vid: Option<String>,
    /// USB product id (hex).
    pub pid: Option<String>,
    /// USB manufacturer string.
    pub manufacturer: Option<String>,
    /// USB product string.
    pub product: Option<String>,
    /// USB serial number.
    pub serial_number: Option<String>,
}

/// The ports `serialport` finds.
pub fn list() -> anyhow::Result<Vec<PortInfo>> {
    let ports = serialport::available_ports().map_err(|e| anyhow::anyhow!("cannot list serial ports: {e}"))?;
    Ok(ports
        .into_iter()
        .map(|p| {
            let (kind, usb) = match p.port_type {
                SerialPortType::UsbPort(u) => ("usb", Some(u)),
                SerialPortType::PciPort => ("pci", None),
                SerialPortType::BluetoothPort => ("bluetooth", None),
                SerialPortType::Unknown => ("unknown", None),
            };
            PortInfo {
                device: p.port_name,
                kind,
                vid: usb.as_ref().map(|u| format!("{:04x}", u.vid)),
                pid: usb.as_ref().map(|u| format!("{:04x}", u.pid)),
                manufacturer: usb.as_ref().and_then(|u| u.manufacturer.clone()),
                product: usb.as_ref().and_then(|u| u.product.clone()),
                serial_number: usb.and_then(|u| u.serial_number),
            }
        })
        .collect())
}

/// Runs `vrwcal ports`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ports = list()?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&ports)?);
        return Ok(());
    }
    if ports.is_empty() {
        println!("no serial ports found");
    }
    for p in &ports {
        match (&p.vid, &p.pid) {
            (Some(vid), Some(pid)) => println!(
                "{}  usb {vid}:{pid}  {} {}",
                p.device,
                p.manufacturer.as_deref().unwrap_or(""),
                p.product.as_deref().unwrap_or("")
            ),
            _ => println!("{}  {}", p.device, p.kind),
        }
    }
    Ok(())
}
