"""The render job service: jobs of frames in a SQL store, claimed by workers under leases,
rendered with warpshade and published with fencing (see service/worker.py), served over HTTP
(service/api.py) and driven from the `warpshade` command line (service/cli.py)."""
