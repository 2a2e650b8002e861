"""A site of several robots (issue 21, docs/site.md).

| module        | what it holds                                                          |
|---------------|------------------------------------------------------------------------|
| `schemas`     | every message of the site API and the lease API, `site.toml`            |
| `leases`      | the cell's lease table (fencing epochs) and the coordinator's lease book |
| `planner`     | zone geometry checks, reach, separation, the assignment of zones         |
| `journal`     | the coordinator's own sqlite journal: jobs, zones, epochs, tie ledger    |
| `link`        | the cell's side: lease checks before every tie, tie records to the site |
| `coordinator` | `SiteCoordinator`: discovery, leases, assignment, failover, the API     |
| `router`      | a zenoh router as a Python session in router mode                       |
| `bench`       | `rebar-cell bench site`: cells, router and coordinator as processes     |
| `figures`     | the bench's figures: double ties, the sim-clock schedule                 |
"""
