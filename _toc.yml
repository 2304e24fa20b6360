# The table of contents: only the files listed here are built (only_build_toc_files in _config.yml).
format: jb-book
root: book/00_introduction
parts:
  - caption: Geometry and data
    chapters:
      - file: book/01_fisheye_geometry
      - file: book/02_synthetic_world
      - file: book/03_view_synthesis
  - caption: The objective
    chapters:
      - file: book/04_photometric_losses
  - caption: The network
    chapters:
      - file: book/05_self_attention_encoder
      - file: book/06_semantic_guidance
  - caption: Appendices
    chapters:
      - file: book/e_fast_layers
