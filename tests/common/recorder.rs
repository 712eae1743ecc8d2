//! One recorder for everything a test watches arrive: typed items, each stamped with the
//! instant it was recorded, pushed by any task and read or waited on by the test. Every wait
//! is bounded, and wakes on each push (no polling).

use std::ops::Deref;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::watch;

/// An item and the instant it was recorded.
#[derive(Debug, Clone)]
pub struct Stamped<T> {
    /// When it was recorded.
    pub at: Instant,
    /// What was recorded.
    pub item: T,
}

impl<T> Deref for Stamped<T> {
    type Target = T;

    fn deref(&self) -> &T {
        &self.item
    }
}

/// Items in the order they were pushed; clones share them.
pub struct Recorder<T> {
    items: Arc<Mutex<Vec<Stamped<T>>>>,
    pushes: Arc<watch::Sender<u64>>,
}

impl<T> Clone for Recorder<T> {
    fn clone(&self) -> Self {
        Self {
            items: self.items.clone(),
            pushes: self.pushes.clone(),
        }
    }
}

impl<T> Default for Recorder<T> {
    fn default() -> Self {
        Self {
            items: Arc::default(),
            pushes: Arc::new(watch::channel(0).0),
        }
    }
}

impl<T: Clone> Recorder<T> {
    /// Record `item` now.
    pub fn push(&self, item: T) {
        self.push_at(Instant::now(), item);
    }

    /// Record `item` as of `at`.
    pub fn push_at(&self, at: Instant, item: T) {
        self.items.lock().unwrap().push(Stamped { at, item });
        self.pushes.send_modify(|n| *n += 1);
    }

    /// Everything so far.
    pub fn all(&self) -> Vec<Stamped<T>> {
        self.items.lock().unwrap().clone()
    }

    /// How many items so far.
    pub fn len(&self) -> usize {
        self.items.lock().unwrap().len()
    }

    /// What `f` maps to `Some`, with the instant each was recorded.
    pub fn select<R>(&self, f: impl Fn(&Stamped<T>) -> Option<R>) -> Vec<(Instant, R)> {
        self.items
            .lock()
            .unwrap()
            .iter()
            .filter_map(|s| f(s).map(|r| (s.at, r)))
            .collect()
    }

    /// Wait at most `secs` until `pred` holds for the items so far (panics naming `what`).
    pub async fn wait_for(&self, secs: f64, what: &str, pred: impl Fn(&[Stamped<T>]) -> bool) {
        let mut pushes = self.pushes.subscribe();
        let items = &self.items;
        let held = async {
            pushes
                .wait_for(|_| pred(&items.lock().unwrap()))
                .await
                .map(|_| ())
        };
        match tokio::time::timeout(Duration::from_secs_f64(secs), held).await {
            Ok(r) => r.expect("the recorder outlives its waits"),
            Err(_) => panic!("timed out after {secs} s: {what}"),
        }
    }

    /// Wait at most `secs` until `f` selects at least `n` items; returns all it selects.
    pub async fn wait_select<R>(
        &self,
        secs: f64,
        what: &str,
        n: usize,
        f: impl Fn(&Stamped<T>) -> Option<R>,
    ) -> Vec<(Instant, R)> {
        self.wait_for(secs, what, |items| {
            items.iter().filter(|s| f(s).is_some()).count() >= n
        })
        .await;
        self.select(f)
    }

    /// Wait at most `secs` until an item recorded at or after `t` arrives: the stream has
    /// covered everything up to `t`.
    pub async fn wait_past(&self, t: Instant, secs: f64, what: &str) {
        self.wait_for(secs, what, |items| items.last().is_some_and(|s| s.at >= t))
            .await
    }
}
