//! How long each partner's messages take to arrive: the signal of a slow link.
//!
//! A zenoh message carries its send time (microseconds since the Unix epoch); the receiver
//! records, per sender, arrival − send. On a healthy network that is the transfer time (well
//! under a millisecond for a gradient piece between hosts of one rack); behind a slow or
//! rate-limited link it is the time the message queued at the sender's end. The rank loop
//! takes the sums once a step and reduces them beside the gradient, so rank 0 reports every
//! rank's mean delay as a sender and the coordinator can name a slow host. It needs the
//! hosts' clocks synchronised (NTP keeps them within a millisecond or so on a LAN; a skew
//! shows as a constant offset of that host's figure). Same-host messages (iceoryx2) are not
//! measured: they do not cross a link.

use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

/// Per-sender sums of message delays, shared by a link (which records) and its rank loop
/// (which takes them each step), possibly on different threads.
#[derive(Debug, Default)]
pub struct SendDelays {
    /// Sender rank → (sum of delays in ms, messages).
    by_sender: Mutex<Vec<(f64, u32)>>,
}

/// Microseconds since the Unix epoch, now (0 if the clock is before it).
pub fn now_micros() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

impl SendDelays {
    /// Records one message from `sender` sent at `sent_micros` (its header's time), now.
    pub fn record(&self, sender: usize, sent_micros: u64) {
        let ms = now_micros().saturating_sub(sent_micros) as f64 / 1000.0;
        let mut v = self.by_sender.lock().unwrap_or_else(|e| e.into_inner());
        if v.len() <= sender {
            v.resize(sender + 1, (0.0, 0));
        }
        v[sender].0 += ms;
        v[sender].1 += 1;
    }

    /// The sums since the last take, for senders `0..world`: (sum of delays in ms, count);
    /// resets them.
    pub fn take(&self, world: usize) -> Vec<(f32, f32)> {
        let mut v = self.by_sender.lock().unwrap_or_else(|e| e.into_inner());
        let out = (0..world)
            .map(|r| v.get(r).map_or((0.0, 0.0), |&(s, n)| (s as f32, n as f32)))
            .collect();
        v.clear();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delays_sum_per_sender_and_reset_on_take() {
        let d = SendDelays::default();
        let t = now_micros();
        d.record(2, t.saturating_sub(40_000));
        d.record(2, t.saturating_sub(20_000));
        d.record(0, t);
        let got = d.take(3);
        assert_eq!(got[1], (0.0, 0.0));
        assert_eq!((got[0].1, got[2].1), (1.0, 2.0));
        assert!(got[2].0 >= 60.0 && got[2].0 < 1000.0, "{got:?}");
        assert!(d.take(3).iter().all(|&(_, n)| n == 0.0));
    }
}
