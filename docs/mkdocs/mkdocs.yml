# The documentation site: `mkdocs build --strict -f docs/mkdocs/mkdocs.yml` (tests/test_docs.py runs it).
# The pages are docs/ itself; this file sits one folder down because mkdocs refuses a docs_dir that
# is the folder of its own configuration file.
site_name: shoreline
site_description: GPS-free boundary following by robot formations (Zhang & Haq), as networked robot firmware
docs_dir: ..
site_dir: ../../site
exclude_docs: |
  mkdocs/
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - User guide:
      - Runs: guide/runs.md
      - Commands: guide/commands.md
      - Scenarios: guide/scenarios.md
      - Scenario reference: scenario-reference.md
      - Faults: guide/faults.md
      - Studies: guide/studies.md
      - Recording and replay: guide/recording.md
      - Several hosts: guide/hosts.md
      - Real time: guide/realtime.md
  - Design:
      - Processes and topics: design/processes.md
      - The firmware's tick: design/firmware.md
      - Estimation: design/estimation.md
      - Sensing: design/sensing.md
      - Security: design/security.md
      - Zenoh notes: design/zenoh.md
  - The paper: paper.md
  - Scale: scale.md
  - Perception without labels: perception.md
  - Performance: performance/index.md
