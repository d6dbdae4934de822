"""``drivebet demo``: the whole pipeline in one command, resumable stage by stage.

record highway-env + SUMO -> build samples -> train VQ-BeT and the MLP baseline (side by side,
one thread each) -> one DAgger round (the VQ-BeT drives, the expert labels the states it visits,
samples rebuilt with those labels, VQ-BeT warm-started on them in a second process while the
behaviour probes (VQ-BeT, MLP, CV) run) -> open-loop report (VQ-BeT, its DAgger round, MLP, CV) ->
closed-loop episodes in highway-env
(expert, CV, MLP, VQ-BeT, VQ-BeT + sample-and-select; then the DAgger round's VQ-BeT) -> DIR/report.md.

The pipeline is one table (``stages.demo_stages``): each stage names the CLI subcommand a user
would run, the folders it reads and the folder it writes under DIR. ``runner`` runs the table in
order (in-process, printed as it runs; a background stage in a second process, waited for before the
first stage that reads its folder). A stage whose output is complete is skipped on a rerun; an
interrupted training run resumes from its last checkpoint. ``report`` writes DIR/report.md.
"""
