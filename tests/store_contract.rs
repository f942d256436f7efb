//! The `Store` contract, checked the same way on sled and on a real PostgreSQL cluster: ids in
//! request order, repeats skipped (also within one batch), all-or-nothing batches, deletes, the
//! snapshot at load, and (PostgreSQL) the change feed paged by a small limit and seen from a
//! second connection as another node sees it.

use crate::common;
use common::server::pg::Postgres;
use common::unit;
use overlapd::error::Error;
use overlapd::store::{Cursor, Event, NewPlace, PlaceMeta, Store, StoreSpec};

fn place(session: &str, seq: u64) -> NewPlace {
    let mut pose = [0f64; 16];
    for i in 0..4 {
        pose[i * 5] = 1.0;
    }
    pose[3] = seq as f64;
    NewPlace {
        meta: PlaceMeta { session: session.into(), vehicle: "v".into(), sequence: seq, timestamp_ms: 7, pose },
        descriptor: unit(seq + 1),
        geometry: geometry(seq),
    }
}

/// Every even sequence number carries a geometry (bytes the store keeps as given).
fn geometry(seq: u64) -> Option<Vec<u8>> {
    seq.is_multiple_of(2).then(|| (0..600 + seq as usize).map(|i| (i as u64 * 31 + seq) as u8).collect())
}

/// Writes and reads on a fresh store; returns the map for [`after_reopen`].
async fn contract(store: &dyn Store) -> overlapd::store::MapRecord {
    let m = store.create_map("m", 1, "fp", "id", true).await.unwrap();
    assert!(m.keep_geometry);
    assert!(matches!(store.create_map("m", 1, "fp", "id", false).await, Err(Error::AlreadyExists { .. })));
    let ins = store.insert_places(&m, 5, (0..25).map(|i| place("a", i)).collect()).await.unwrap();
    let ids: Vec<u64> = ins.ids.iter().map(|i| i.unwrap()).collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "ids increase in request order: {ids:?}");
    // a repeat is skipped, within a batch too; a new (session, sequence) is stored
    let again = store.insert_places(&m, 5, vec![place("a", 3), place("b", 3), place("b", 3)]).await.unwrap();
    assert_eq!(again.ids[0], None);
    assert!(again.ids[1].is_some());
    assert_eq!(again.ids[2], None);
    assert_eq!(again.records.len(), 1);
    assert!(store.has_session_sequence(&m, "b", 3).await.unwrap());
    assert!(!store.has_session_sequence(&m, "b", 4).await.unwrap());
    // the record comes back exactly
    let p = store.place(ids[4]).await.unwrap().unwrap();
    assert_eq!(p.meta, place("a", 4).meta);
    assert_eq!(p.descriptor, unit(5));
    assert_eq!((p.map_id, p.created_ms), (m.id, 5));
    // geometry comes back as written, and a place without one has none
    assert_eq!(store.geometry(ids[4]).await.unwrap(), geometry(4));
    assert_eq!(store.geometry(ids[5]).await.unwrap(), None);
    assert_eq!(store.geometry(u64::MAX >> 1).await.unwrap(), None);
    // pages in id order
    let page = store.list_places(&m, 0, 10).await.unwrap();
    assert_eq!(page.iter().map(|p| p.id).collect::<Vec<_>>(), ids[..10]);
    let rest = store.list_places(&m, ids[9], 100).await.unwrap();
    assert_eq!(rest.len(), 16);
    // deletes, and a second delete is NotFound
    store.delete_place(&p).await.unwrap();
    assert!(store.place(ids[4]).await.unwrap().is_none());
    assert_eq!(store.geometry(ids[4]).await.unwrap(), None, "the geometry goes with its place");
    assert!(matches!(store.delete_place(&p).await, Err(Error::NotFound { .. })));
    m
}

/// A reopened store loads the same maps and places; then the map goes, with its places.
async fn after_reopen(store: &dyn Store, m: overlapd::store::MapRecord) {
    let snap = store.load().await.unwrap();
    assert_eq!(snap.maps, vec![m.clone()]);
    assert_eq!(snap.places.len(), 25);
    assert!(snap.places.windows(2).all(|w| w[0].id < w[1].id));
    assert_eq!(snap.places[3].descriptor, unit(4));
    // geometry survives the reopen, and goes with its map
    let with_geometry: Vec<u64> = snap.places.iter().filter(|p| p.meta.sequence % 2 == 0).map(|p| p.id).collect();
    assert_eq!(store.geometry(with_geometry[1]).await.unwrap(), geometry(snap.places[2].meta.sequence));
    assert_eq!(store.delete_map(&m).await.unwrap(), 25);
    for id in &with_geometry {
        assert_eq!(store.geometry(*id).await.unwrap(), None, "place {id}'s geometry went with the map");
    }
    let kept_none = store.create_map("none", 1, "fp", "id", false).await.unwrap();
    assert!(!kept_none.keep_geometry);
    assert!(!store.load().await.unwrap().maps.iter().find(|r| r.name == "none").unwrap().keep_geometry);
    store.delete_map(&kept_none).await.unwrap();
    assert!(matches!(store.delete_map(&m).await, Err(Error::NotFound { .. })));
    // inserting into a deleted map is refused
    assert!(matches!(store.insert_places(&m, 5, vec![place("c", 1)]).await, Err(Error::NotFound { .. })));
}

#[test]
fn sled_keeps_the_store_contract() {
    let dir = common::tempdir();
    let spec = StoreSpec::Sled(dir.path().join("data"));
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let store = spec.open().await.unwrap();
        assert!(!store.shared());
        let m = contract(store.as_ref()).await;
        // one process owns a sled directory: its feed is always empty
        let ch = store.changes(Cursor::default(), 10).await.unwrap();
        assert!(ch.events.is_empty() && ch.places.is_empty() && !ch.more);
        drop(store);
        let store = spec.open().await.unwrap();
        after_reopen(store.as_ref(), m).await;
        drop(store);
        assert!(spec.open().await.unwrap().load().await.unwrap().maps.is_empty());
    });
}

#[test]
fn postgres_keeps_the_store_contract_and_its_feed_pages_in_commit_order() {
    let pg = Postgres::start();
    let url = pg.url();
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    rt.block_on(async {
        let spec = StoreSpec::Postgres(url.clone());
        let a = spec.open().await.unwrap();
        let b = spec.open().await.unwrap();
        assert!(a.shared());
        let start = b.load().await.unwrap().cursor;
        let m = contract(a.as_ref()).await;
        after_reopen(spec.open().await.unwrap().as_ref(), m).await;
        // what b sees of a's history, paged 7 places at a time: the map came and went, and
        // none of its places survives
        let mut cursor = start;
        let mut events = Vec::new();
        let mut places = 0;
        loop {
            let ch = b.changes(cursor, 7).await.unwrap();
            assert!(ch.places.len() <= 7);
            events.extend(ch.events);
            places += ch.places.len();
            cursor = ch.cursor;
            if !ch.more {
                break;
            }
        }
        assert_eq!(places, 0, "every place went with its map");
        assert!(matches!(events.last(), Some(Event::MapDeleted { .. })), "{events:?}");
        // a live map: b pages through 30 new places in id order, then sees nothing more
        let m = a.create_map("live", 2, "fp", "id", true).await.unwrap();
        a.insert_places(&m, 5, (0..30).map(|i| place("z", i)).collect()).await.unwrap();
        let mut got = Vec::new();
        let mut created = false;
        loop {
            let ch = b.changes(cursor, 7).await.unwrap();
            created |= ch.events.iter().any(|e| matches!(e, Event::MapCreated(r) if r.name == "live"));
            got.extend(ch.places.iter().map(|p| p.id));
            cursor = ch.cursor;
            if !ch.more {
                break;
            }
        }
        assert!(created);
        assert_eq!(got.len(), 30);
        assert!(got.windows(2).all(|w| w[0] < w[1]));
        let ch = b.changes(cursor, 7).await.unwrap();
        assert!(ch.events.is_empty() && ch.places.is_empty() && ch.cursor == cursor);
        // a notification wakes a waiting store at once (first take the wake-up the earlier
        // writes left)
        b.wait_for_change(std::time::Duration::from_millis(50)).await;
        b.wait_for_change(std::time::Duration::from_millis(50)).await;
        let waiter = {
            let b = b.clone();
            tokio::spawn(async move {
                let t = std::time::Instant::now();
                b.wait_for_change(std::time::Duration::from_secs(5)).await;
                t.elapsed()
            })
        };
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        a.insert_places(&m, 5, vec![place("z", 100)]).await.unwrap();
        let waited = waiter.await.unwrap();
        assert!(
            waited >= std::time::Duration::from_millis(250) && waited < std::time::Duration::from_secs(2),
            "woken by the NOTIFY of the insert at 300 ms, not earlier nor by the 5 s timeout: {waited:?}"
        );
    });
}
