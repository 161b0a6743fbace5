"""Studies: sweeps over configs (spec, naming, record, runner, command) and their aggregation
into tables and plots."""
