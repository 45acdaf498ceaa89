# Unit tests of the alert rules: `promtool test rules deploy/prometheus/tests/iarl_test.yml` (run by
# tests/test_deploy_monitoring.py where promtool is installed, and by scripts/ci_compose.sh). Every alert has a
# case where it fires and one where it does not; the first test is a whole run that finishes, after which nothing
# may fire (tests/test_deploy_monitoring.py checks that it lists every alert of the rules).
# Series are one sample a minute; `_` is a minute without a sample (a target gone: its series go stale).
rule_files:
  - ../rules/iarl.yml
evaluation_interval: 1m

tests:
  # --- a run that finishes: the learner trains for an hour and exits 0 (done), the actors and the evaluator stay,
  # idle; the last evaluation's IR is worse than the best one. No alert, before or after the end.
  - name: a finished run fires nothing
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x59 0x59'}
      - {series: 'process_start_time_seconds{job="iarl-learner", instance="learner:9100"}', values: '0x59 _x59'}
      - {series: 'iarl_learner_frames{job="iarl-learner", instance="learner:9100"}', values: '0+200x59 _x59'}
      - {series: 'iarl_learner_version{job="iarl-learner", instance="learner:9100"}', values: '0+1x59 _x59'}
      - {series: 'iarl_learner_done{job="iarl-learner", instance="learner:9100"}', values: '0x58 1 _x59'}
      - {series: 'iarl_learner_checkpoint_failures_total{job="iarl-learner", instance="learner:9100"}', values: '0x59 _x59'}
      - {series: 'iarl_learner_frames_written_off_total{job="iarl-learner", instance="learner:9100"}', values: '0x59 _x59'}
      - {series: 'up{job="iarl-actor", instance="10.0.0.5:9102"}', values: '1x119'}
      - {series: 'up{job="iarl-actor", instance="10.0.0.6:9102"}', values: '1x119'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x59 17700x59'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+300x59 17700x59'}
      - {series: 'iarl_actor_weights_version{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+1x59 59x59'}
      - {series: 'iarl_actor_weights_version{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+1x59 59x59'}
      - {series: 'iarl_rejected_total{job="iarl-learner", instance="learner:9100", kind="traj", reason="bad_shape"}', values: '0x59 _x59'}
      - {series: 'up{job="iarl-evaluator", instance="evaluator:9101"}', values: '1x119'}
      - {series: 'iarl_eval_intervention_ratio{job="iarl-evaluator", instance="evaluator:9101"}', values: '0.5-0.005x55 0.6x63'}
      - {series: 'up{job="iarl-router", instance="router:9104"}', values: '1x119'}
    alert_rule_test:
      - {eval_time: 61m, alertname: IarlLearnerStalled, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlLearnerRestarting, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlCheckpointFailed, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlPolicyLagHigh, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlActorStalled, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlActorGone, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlNoActors, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlDroneSpoolGrowing, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlInterventionRateRising, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlRejectionsRising, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlTargetDown, exp_alerts: []}
      - {eval_time: 61m, alertname: IarlLearnerDown, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlLearnerStalled, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlLearnerRestarting, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlCheckpointFailed, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlPolicyLagHigh, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlActorStalled, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlActorGone, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlNoActors, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlDroneSpoolGrowing, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlInterventionRateRising, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlRejectionsRising, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlTargetDown, exp_alerts: []}
      - {eval_time: 75m, alertname: IarlLearnerDown, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlLearnerStalled, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlLearnerRestarting, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlCheckpointFailed, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlPolicyLagHigh, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlActorStalled, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlActorGone, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlNoActors, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlDroneSpoolGrowing, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlInterventionRateRising, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlRejectionsRising, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlTargetDown, exp_alerts: []}
      - {eval_time: 95m, alertname: IarlLearnerDown, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlLearnerStalled, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlLearnerRestarting, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlCheckpointFailed, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlPolicyLagHigh, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlActorStalled, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlActorGone, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlNoActors, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlDroneSpoolGrowing, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlInterventionRateRising, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlRejectionsRising, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlTargetDown, exp_alerts: []}
      - {eval_time: 119m, alertname: IarlLearnerDown, exp_alerts: []}

  # --- the learner -------------------------------------------------------------------------------------------
  - name: IarlLearnerDown fires when the learner stops before its budget is trained
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x29 0x30'}
      - {series: 'iarl_learner_done{job="iarl-learner", instance="learner:9100"}', values: '0x29 _x30'}
    alert_rule_test:
      - {eval_time: 29m, alertname: IarlLearnerDown, exp_alerts: []}
      - eval_time: 35m
        alertname: IarlLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "the learner learner:9100 is down before its run is done"
              description: "docker compose ps -a learner; docker compose logs learner"

  - name: IarlLearnerDown fires for a learner that never served its metrics
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '0x30'}
    alert_rule_test:
      - eval_time: 10m
        alertname: IarlLearnerDown
        exp_alerts:
          - exp_labels: {severity: critical, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "the learner learner:9100 is down before its run is done"
              description: "docker compose ps -a learner; docker compose logs learner"

  - name: IarlLearnerStalled fires when no frames are trained for 20 minutes
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x59'}
      - {series: 'process_start_time_seconds{job="iarl-learner", instance="learner:9100"}', values: '0x59'}
      - {series: 'iarl_learner_frames{job="iarl-learner", instance="learner:9100"}', values: '0+1000x20 20000x39'}
    alert_rule_test:
      - {eval_time: 35m, alertname: IarlLearnerStalled, exp_alerts: []}
      - eval_time: 50m
        alertname: IarlLearnerStalled
        exp_alerts:
          - exp_labels: {severity: warning, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "learner learner:9100 trained no frames for 20 minutes"
              description: "No iteration completed: are actors flying (IarlActorStalled, IarlActorGone)? docker compose logs learner"

  - name: IarlLearnerStalled does not fire while frames are trained, nor in a learner's first 20 minutes
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x59'}
      - {series: 'process_start_time_seconds{job="iarl-learner", instance="learner:9100"}', values: '0x59'}
      - {series: 'iarl_learner_frames{job="iarl-learner", instance="learner:9100"}', values: '0x18 10000+10000x40'}
    alert_rule_test:
      - {eval_time: 18m, alertname: IarlLearnerStalled, exp_alerts: []}
      - {eval_time: 50m, alertname: IarlLearnerStalled, exp_alerts: []}

  - name: IarlLearnerRestarting fires on two restarts in an hour, not on one
    interval: 1m
    input_series:
      - {series: 'process_start_time_seconds{job="iarl-learner", instance="learner:9100"}', values: '0x10 660x20 1920x20'}
      - {series: 'process_start_time_seconds{job="iarl-learner", instance="other:9100"}', values: '0x10 660x40'}
    alert_rule_test:
      - {eval_time: 20m, alertname: IarlLearnerRestarting, exp_alerts: []}
      - eval_time: 40m
        alertname: IarlLearnerRestarting
        exp_alerts:
          - exp_labels: {severity: critical, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "learner learner:9100 restarted 2 times in the last hour"
              description: "docker compose ps -a learner (exit code), docker compose logs --tail 100 learner (the error, or OOM)"

  - name: IarlCheckpointFailed fires on a failed save, and not without one
    interval: 1m
    input_series:
      - {series: 'iarl_learner_checkpoint_failures_total{job="iarl-learner", instance="learner:9100"}', values: '0x10 1x20'}
      - {series: 'iarl_learner_checkpoint_failures_total{job="iarl-learner", instance="other:9100"}', values: '0x30'}
    alert_rule_test:
      - {eval_time: 9m, alertname: IarlCheckpointFailed, exp_alerts: []}
      - eval_time: 12m
        alertname: IarlCheckpointFailed
        exp_alerts:
          - exp_labels: {severity: critical, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "learner learner:9100 failed to save a checkpoint"
              description: "The learner logs the reason (disk full, permissions of the runs volume): docker compose logs learner | grep -i checkpoint"

  - name: IarlPolicyLagHigh fires for an actor more than 2 versions behind, not for one 2 behind
    interval: 1m
    input_series:
      - {series: 'iarl_learner_version{job="iarl-learner", instance="learner:9100"}', values: '10x20'}
      - {series: 'iarl_actor_weights_version{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '8x20'}
      - {series: 'iarl_actor_weights_version{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '6x20'}
    alert_rule_test:
      - {eval_time: 3m, alertname: IarlPolicyLagHigh, exp_alerts: []}
      - eval_time: 10m
        alertname: IarlPolicyLagHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: iarl-actor, instance: "10.0.0.6:9102", actor: actor1}
            exp_annotations:
              summary: "actor actor1 flies weights 4 versions behind the learner"
              description: "It does not receive the weights broadcast: iarl_rejected_total{kind=\"weights\"} of that actor, its logs, its link to the router"

  # --- the actors --------------------------------------------------------------------------------------------
  - name: IarlActorStalled fires for a hung actor while the others fly, not for a drone on the ground
    interval: 1m
    input_series:
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x30'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+300x10 3000x20'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.1.0.9:9102", actor="drone1"}', values: '50x30'}
      - {series: 'iarl_actor_spool_chunks{job="iarl-actor", instance="10.1.0.9:9102", actor="drone1"}', values: '0x30'}
    alert_rule_test:
      - {eval_time: 12m, alertname: IarlActorStalled, exp_alerts: []}
      - eval_time: 25m
        alertname: IarlActorStalled
        exp_alerts:
          - exp_labels: {severity: warning, actor: actor1}
            exp_annotations:
              summary: "actor actor1 flew no frames for 10 minutes while the learner was collecting"
              description: "Hung actor or expert: docker compose logs actor | grep 'actor1'; restart that replica (docker restart <container>)"

  - name: IarlActorStalled fires for a lone hung actor whose grant the learner writes off
    interval: 1m
    input_series:
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x10 3000x20'}
      - {series: 'iarl_learner_frames_written_off_total{job="iarl-learner", instance="learner:9100"}', values: '0x10 0+100x20'}
    alert_rule_test:
      - eval_time: 25m
        alertname: IarlActorStalled
        exp_alerts:
          - exp_labels: {severity: warning, actor: actor0}
            exp_annotations:
              summary: "actor actor0 flew no frames for 10 minutes while the learner was collecting"
              description: "Hung actor or expert: docker compose logs actor | grep 'actor0'; restart that replica (docker restart <container>)"

  - name: IarlActorStalled does not fire while the whole fleet waits for an update
    interval: 1m
    input_series:
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x10 3000x20'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+300x10 3000x20'}
      - {series: 'iarl_learner_frames_written_off_total{job="iarl-learner", instance="learner:9100"}', values: '0x30'}
    alert_rule_test:
      - {eval_time: 25m, alertname: IarlActorStalled, exp_alerts: []}

  - name: IarlActorGone fires for a stopped replica while the learner runs
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x30'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x30'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+300x10 _x20'}
    alert_rule_test:
      - {eval_time: 12m, alertname: IarlActorGone, exp_alerts: []}
      - eval_time: 25m
        alertname: IarlActorGone
        exp_alerts:
          - exp_labels: {severity: warning, actor: actor1}
            exp_annotations:
              summary: "actor actor1 stopped reporting"
              description: "docker compose ps -a actor (exit code 3: no free login slot; others: docker compose logs actor)"

  - name: IarlActorGone does not fire once the learner has finished, nor for a replica restarted under its slot
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x10 0x20'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.5:9102", actor="actor0"}', values: '0+300x10 _x20'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.6:9102", actor="actor1"}', values: '0+300x10 _x3'}
      - {series: 'iarl_actor_frames_total{job="iarl-actor", instance="10.0.0.7:9102", actor="actor1"}', values: '_x14 0+300x16'}
    alert_rule_test:
      - {eval_time: 25m, alertname: IarlActorGone, exp_alerts: []}

  - name: IarlNoActors fires when the learner runs without any actor, and not with one
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x20'}
      - {series: 'up{job="iarl-actor", instance="10.0.0.5:9102"}', values: '_x20'}
    alert_rule_test:
      - eval_time: 10m
        alertname: IarlNoActors
        exp_alerts:
          - exp_labels: {severity: critical}
            exp_annotations:
              summary: "the learner runs without any actor"
              description: "docker compose ps -a actor; docker compose up -d --scale actor=N"

  - name: IarlNoActors does not fire with an actor up
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x20'}
      - {series: 'up{job="iarl-actor", instance="10.0.0.5:9102"}', values: '1x20'}
    alert_rule_test:
      - {eval_time: 10m, alertname: IarlNoActors, exp_alerts: []}

  - name: IarlDroneSpoolGrowing fires for a growing spool, not for a steady one
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x30'}
      - {series: 'iarl_actor_spool_chunks{job="iarl-actor", instance="10.1.0.9:9102", actor="drone1"}', values: '0+2x30'}
      - {series: 'iarl_actor_spool_chunks{job="iarl-actor", instance="10.1.0.8:9102", actor="drone2"}', values: '30x30'}
    alert_rule_test:
      - {eval_time: 15m, alertname: IarlDroneSpoolGrowing, exp_alerts: []}
      - eval_time: 25m
        alertname: IarlDroneSpoolGrowing
        exp_alerts:
          - exp_labels: {severity: warning, job: iarl-actor, instance: "10.1.0.9:9102", actor: drone1}
            exp_annotations:
              summary: "drone drone1 spools chunks the learner does not acknowledge"
              description: "The drone's link to the router, its login, iarl_rejected_total{kind=\"ack\"} on the drone and {kind=\"traj\"} on the learner"

  # --- training ------------------------------------------------------------------------------------------------
  - name: IarlInterventionRateRising fires when IR stays above its best, not while it falls
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x119'}
      - {series: 'iarl_eval_intervention_ratio{job="iarl-evaluator", instance="evaluator:9101"}', values: '0.3x59 0.5x59'}
      - {series: 'iarl_eval_intervention_ratio{job="iarl-evaluator", instance="other:9101"}', values: '0.5-0.002x119'}
    alert_rule_test:
      - {eval_time: 80m, alertname: IarlInterventionRateRising, exp_alerts: []}
      - eval_time: 95m
        alertname: IarlInterventionRateRising
        exp_alerts:
          - exp_labels: {severity: warning, job: iarl-evaluator, instance: "evaluator:9101"}
            exp_annotations:
              summary: "intervention rate 20% above its best of the last 2 hours"
              description: "Compare R_NT, KL and beta on the dashboard; the run can resume from an older checkpoint"

  - name: IarlRejectionsRising fires at 1 rejection/s, not at 0.05/s
    interval: 1m
    input_series:
      - {series: 'iarl_rejected_total{job="iarl-learner", instance="learner:9100", kind="traj", reason="bad_shape"}', values: '0+60x30'}
      - {series: 'iarl_rejected_total{job="iarl-evaluator", instance="evaluator:9101", kind="weights", reason="unsigned"}', values: '0+3x30'}
    alert_rule_test:
      - eval_time: 25m
        alertname: IarlRejectionsRising
        exp_alerts:
          - exp_labels: {severity: warning, job: iarl-learner, instance: "learner:9100"}
            exp_annotations:
              summary: "iarl-learner learner:9100 rejects 1 messages/s"
              description: "iarl_rejected_total by kind and reason says which messages; the Grafana dashboard too."

  - name: IarlTargetDown fires for the evaluator down, not for the router up nor for a finished learner
    interval: 1m
    input_series:
      - {series: 'up{job="iarl-evaluator", instance="evaluator:9101"}', values: '1x5 0x20'}
      - {series: 'up{job="iarl-router", instance="router:9104"}', values: '1x25'}
      - {series: 'up{job="iarl-learner", instance="learner:9100"}', values: '1x5 0x20'}
    alert_rule_test:
      - {eval_time: 7m, alertname: IarlTargetDown, exp_alerts: []}
      - eval_time: 10m
        alertname: IarlTargetDown
        exp_alerts:
          - exp_labels: {severity: critical, job: iarl-evaluator, instance: "evaluator:9101"}
            exp_annotations:
              summary: "iarl-evaluator evaluator:9101 is down"
              description: "docker compose ps -a; docker compose logs evaluator router"
