//! The system calls the lab needs that std does not wrap: entering a network namespace,
//! making a TAP device, waiting for a file to become readable, and killing a process by
//! pid. Each is a thin, checked wrapper; nothing else in the crate is unsafe.
#![allow(unsafe_code)] // setns(2), ioctl(TUNSETIFF), poll(2) and kill(2) have no safe std wrapper.

use anyhow::{bail, Context, Result};
use std::fs::File;
use std::os::fd::AsRawFd;
use std::time::Duration;

/// Moves the calling thread into the named network namespace (`ip netns add NAME`).
/// Only this thread moves: sockets and devices it opens afterwards belong to that
/// namespace, and stay there when the thread ends.
pub fn enter_netns(name: &str) -> Result<()> {
    let path = format!("/run/netns/{name}");
    let ns = File::open(&path).with_context(|| format!("opening {path}"))?;
    // SAFETY: a valid open namespace fd; setns changes only this thread's namespace.
    let rc = unsafe { libc::setns(ns.as_raw_fd(), libc::CLONE_NEWNET) };
    if rc != 0 {
        bail!("setns into {name}: {}", std::io::Error::last_os_error());
    }
    Ok(())
}

/// A TAP device (Ethernet frames, no packet information header) named `ifname` in the
/// calling thread's network namespace. It exists while the returned file is open.
pub fn open_tap(ifname: &str) -> Result<File> {
    if ifname.is_empty() || ifname.len() >= libc::IFNAMSIZ {
        bail!("interface name `{ifname}` must be 1 to {} bytes", libc::IFNAMSIZ - 1);
    }
    let tun = File::options()
        .read(true)
        .write(true)
        .open("/dev/net/tun")
        .context("opening /dev/net/tun (needs root, and the tun module)")?;
    #[repr(C)]
    struct IfReq {
        name: [libc::c_char; libc::IFNAMSIZ],
        flags: libc::c_short,
        _pad: [u8; 22],
    }
    let mut req = IfReq {
        name: [0; libc::IFNAMSIZ],
        flags: (libc::IFF_TAP | libc::IFF_NO_PI) as libc::c_short,
        _pad: [0; 22],
    };
    for (dst, src) in req.name.iter_mut().zip(ifname.bytes()) {
        *dst = src as libc::c_char;
    }
    // SAFETY: TUNSETIFF reads and writes one `struct ifreq`, which IfReq lays out (40 bytes).
    let rc = unsafe { libc::ioctl(tun.as_raw_fd(), libc::TUNSETIFF, &mut req as *mut IfReq) };
    if rc != 0 {
        bail!("TUNSETIFF {ifname}: {}", std::io::Error::last_os_error());
    }
    Ok(tun)
}

/// Whether `file` has data to read within `timeout`.
pub fn readable(file: &File, timeout: Duration) -> Result<bool> {
    let mut fds = libc::pollfd {
        fd: file.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    // SAFETY: one valid pollfd for the length of the call.
    let rc = unsafe { libc::poll(&mut fds, 1, ms) };
    if rc < 0 {
        let e = std::io::Error::last_os_error();
        if e.kind() == std::io::ErrorKind::Interrupted {
            return Ok(false);
        }
        bail!("poll: {e}");
    }
    if fds.revents & (libc::POLLERR | libc::POLLNVAL) != 0 {
        bail!("poll: the device is gone");
    }
    Ok(rc > 0 && fds.revents & libc::POLLIN != 0)
}

/// SIGKILL to process `pid` (gone already is not an error).
pub fn kill(pid: u32) -> Result<()> {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        bail!("pid {pid} out of range");
    };
    if pid <= 0 {
        bail!("pid {pid}: not one process");
    }
    // SAFETY: kill(2) with a positive pid signals that one process; no memory is involved.
    let rc = unsafe { libc::kill(pid, libc::SIGKILL) };
    if rc != 0 {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::ESRCH) {
            bail!("kill {pid}: {e}");
        }
    }
    Ok(())
}
