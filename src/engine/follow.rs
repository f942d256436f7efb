//! Following a shared store's change feed, so each node's index applies every write in commit
//! order.

use super::*;

/// How many new places one catch-up reads at a time.
pub(super) const FEED_PAGE: usize = 5000;
/// How often a node polls a shared store when no notification comes.
pub(super) const FEED_POLL: Duration = Duration::from_millis(250);

/// Adds places to the maps they belong to (by map id); places of a map not held are skipped.
pub(super) fn push_places(maps: &mut HashMap<String, MapState>, places: &[PlaceRecord]) {
    let names: HashMap<u32, String> = maps.values().map(|m| (m.rec.id, m.rec.name.clone())).collect();
    for p in places {
        if let Some(st) = names.get(&p.map_id).and_then(|n| maps.get_mut(n)) {
            st.push(p);
        }
    }
}

/// Follows a shared store: catches up whenever it announces a change, and every
/// [`FEED_POLL`] regardless (a missed notification loses nothing). Ends with the engine.
pub(super) async fn follow(engine: std::sync::Weak<Engine>) {
    let mut failing = false;
    loop {
        let Some(e) = engine.upgrade() else { return };
        let store = e.store.clone();
        drop(e);
        store.wait_for_change(FEED_POLL).await;
        let Some(e) = engine.upgrade() else { return };
        match e.catch_up().await {
            Ok(()) if failing => {
                tracing::info!(store = %e.store.describe(), "store reachable again; caught up");
                failing = false;
            }
            Ok(()) => {}
            Err(err) => {
                if !failing {
                    tracing::warn!(error = %err, "cannot follow the store; retrying");
                }
                failing = true;
            }
        }
    }
}
