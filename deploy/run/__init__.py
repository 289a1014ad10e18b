"""Running a formation: the launcher (one process per robot), the in-process engine, studies and clusters
of runs, network-namespace hosts, the router, process life."""
