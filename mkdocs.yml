# `make docs` builds this site into site/ with `mkdocs build --strict`: a broken link or
# anchor, a page left out of the nav, or a repository path that does not exist fails it
# (tests/test_docs.py runs the same build).
site_name: lehpa_mjx
site_description: Deep-RL high-level control of a lower-limb exoskeleton (LEHPA) in a MuJoCo MJX simulation
docs_dir: docs
site_dir: site
exclude_docs: |
  hooks/
hooks:
  - docs/hooks/commands.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Overview: index.md
  - Getting started: getting-started.md
  - Design: design.md
  - Your own subjects: subjects.md
  - Modelling choices: modelling-choices.md
  - Reading the eval report: eval-report.md
  - Exported policies: exports.md
  - Deploying a policy: deploy.md
  - Results:
      - Results: results.md
      - Physics fidelity: fidelity.md
      - Robustness: robustness.md
      - Performance: performance.md
      - History: history.md
  - Commands: commands.md
  - Code layout: code-layout.md
  - Contributing: contributing.md
