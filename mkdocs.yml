# The user guide: `.venv/bin/mkdocs serve` (or `build --strict`); test/test_docs.py builds it.
site_name: pdtm_ros
site_description: A ROS 2 emulator of a pseudo-dynamic structural test lab
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
  highlightjs: false
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - def_list
validation:
  links:
    anchors: warn
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The method: method.md
  - The rig: rig.md
  - Multi-host: multihost.md
  - Safety and the operator: safety.md
  - Hardware: hardware.md
  - Lifecycle design: lifecycle-design.md
  - Tuning, studies, sweeps: studies.md
  - Outputs: outputs.md
  - Validation: validation.md
  - Configuration: configuration.md
  - Commands: cli.md
  - Benchmarks: benchmarks.md
  - Code layout: layout.md
  - Glossary: glossary.md
