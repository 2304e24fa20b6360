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
  - caption: Learning from video
    chapters:
      - file: book/07_dynamic_objects
      - file: book/08_multitask_weighting
  - caption: Training and results
    chapters:
      - file: book/09_training
      - file: book/10_ablations
  - caption: Your own data
    chapters:
      - file: book/11_your_own_camera
  - caption: Appendices
    chapters:
      - file: book/a_synthetic_world
      - file: book/b_dataset_formats
      - file: book/c_fast_camera
      - file: book/d_log_partition
      - file: book/e_fast_layers
      - file: book/f_training_machinery
      - file: book/g_loss_machinery
      - file: book/h_resnet_details
      - file: book/i_your_own_data
      - file: book/j_ablation_machinery
