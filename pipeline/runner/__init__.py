"""bpy-free orchestration: workspace, background jobs, command line, report, ablation, benchmark."""
