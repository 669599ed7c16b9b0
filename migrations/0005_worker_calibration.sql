-- The worker's calibration (issue 17 §3): the JSON of `shearflow_protocol::Calibration` that
-- `shearflow bench --calibrate` measures and each lease request announces, per fluid model and
-- grid; `POST /v1/estimates` answers for the calibrated worker that would finish a case soonest.
-- It replaces the single REAL figure that 0004 reserved (`workers.calibration`, never written by
-- any worker and left NULL from here on). Depends on 0004 only.
ALTER TABLE workers ADD COLUMN calibration_json TEXT;
