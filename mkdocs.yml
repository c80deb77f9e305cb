site_name: clearance
site_description: A collision server for real-time collision avoidance of robot manipulators, built from point clouds
repo_url: ""
docs_dir: docs
strict: true

theme:
  name: material
  font: false  # system fonts: the site needs nothing from the internet
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      primary: blue grey
      accent: deep orange

# docs/_pending: the pages' new sections, written by the engineers who build them, folded in by hand
exclude_docs: |
  _pending/
  _hooks/
  *.py

hooks:
  - docs/_hooks/clearance_docs.py

validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: false
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            docstring_section_style: list
            separate_signature: true
            show_signature_annotations: true
            merge_init_into_class: true
            filters: ["!^_"]
            show_if_no_docstring: true
            docstring_style: numpy
            extensions: ["docs/_hooks/griffe_fields.py:FieldLists"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Your own robot and scenes: robots.md
  - Point files and sensors: sensors.md
  - Sensing and the self-filter: sensing.md
  - The collision server: server.md
  - Wire protocol v1: protocol.md
  - The distance engine: engine.md
  - The controller and the law: controller.md
  - Planning: planning.md
  - The paper's experiment: experiment.md
  - ROS 2: ros2.md
  - The live view: view.md
  - Reliability and security: reliability.md
  - Benchmarks: benchmarks.md
  - CLI reference: cli.md
  - Python API:
      - api/index.md
      - Client: api/client.md
      - Messages: api/messages.md
      - Control topics: api/control.md
      - Control law: api/law.md
      - Distance engine: api/engine.md
  - Development: development.md
  - Changelog: changelog.md
