-- 0002 geometry: a place's compact geometry for pose estimation (schema version 2).
-- The voxel-downsampled scan (`src/pose/geometry.rs`: a version byte, the voxel size, a count,
-- then i16 centimetre triples), written in the same transaction as its place and deleted with
-- it; NULL where a place has none (uploaded as a descriptor without a cloud, stored before this
-- migration, or in a map that keeps none). Read one place at a time, never by a full load.
ALTER TABLE places ADD COLUMN geometry bytea;

-- Whether a map stores the geometry of its places (a map option, fixed at creation).
ALTER TABLE maps ADD COLUMN keep_geometry boolean NOT NULL DEFAULT true;
