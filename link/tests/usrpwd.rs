//! The user/password second factor on a real router (loopback, in this process): a router
//! given a users file opens no session to a client without a login or with a wrong one,
//! and one with a right login gets its messages through.

use aerotouch_link::security::Login;
use aerotouch_link::{LinkConfig, Security};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::time::Duration;
use zenoh::Wait;

fn secret_file(dir: &std::path::Path, name: &str, text: &str) -> std::path::PathBuf {
    let path = dir.join(name);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&path)
        .expect("create");
    f.write_all(text.as_bytes()).expect("write");
    path
}

fn client(endpoint: &str, login: Option<Login>) -> LinkConfig {
    let mut c = LinkConfig::client(endpoint);
    c.security = Security {
        login,
        ..Security::default()
    };
    c
}

/// Opens a client session, giving up after `for_s` (Zenoh's own open retries for ever).
fn try_open(c: LinkConfig, for_s: f64) -> bool {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(c.open().map(|s| {
            let _ = s.close().wait();
        }));
    });
    matches!(rx.recv_timeout(Duration::from_secs_f64(for_s)), Ok(Ok(())))
}

#[test]
fn a_router_with_a_users_file_lets_in_only_those_with_a_login() {
    let dir = std::env::temp_dir().join(format!("aerotouch-usrpwd-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let users = secret_file(&dir, "users", "ground:correct-horse\nvehicle-a:battery-staple\n");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a port")
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut router = LinkConfig::router(&endpoint);
    router.security.users = Some(users);
    let router = router.open().expect("router");
    let got = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let g = got.clone();
    let _sub = router
        .declare_subscriber("t/**")
        .callback(move |_| {
            g.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .wait()
        .expect("subscriber");

    assert!(!try_open(client(&endpoint, None), 3.0), "no login: no session");
    let wrong = Login {
        user: "ground".into(),
        password: "tr0ub4dor".into(),
    };
    assert!(
        !try_open(client(&endpoint, Some(wrong)), 3.0),
        "a wrong password: no session"
    );
    let right = Login::load(&secret_file(&dir, "login", "ground:correct-horse\n")).expect("login");
    let session = client(&endpoint, Some(right)).open().expect("the right login opens");
    for _ in 0..10 {
        session.put("t/x", "1").wait().expect("put");
    }
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while got.load(std::sync::atomic::Ordering::SeqCst) < 10 && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(got.load(std::sync::atomic::Ordering::SeqCst), 10);

    // A login file others may read is refused; so is a router with a login and no users.
    let loose = dir.join("loose");
    std::fs::write(&loose, "ground:correct-horse\n").expect("write");
    let e = Login::load(&loose).expect_err("mode 644");
    assert!(e.to_string().contains("chmod 600"), "{e}");
    let mut bad = LinkConfig::router("tcp/127.0.0.1:0");
    bad.security.login = Login::load(&dir.join("login")).ok();
    let e = bad.open().expect_err("a login without users");
    assert!(e.to_string().contains("--zenoh-users"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
