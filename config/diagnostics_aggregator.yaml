# diagnostic_aggregator's analyzers for the hero-slam nodes: their /diagnostics statuses grouped
# under SLAM in /diagnostics_agg (Tracking, Mapping, Bag replay), as rqt_robot_monitor shows a
# robot's parts. diagnostic_aggregator is a ROS 2 package (apt: ros-jazzy-diagnostic-aggregator),
# not a PyPI wheel:
#   ros2 run diagnostic_aggregator aggregator_node --ros-args --params-file config/diagnostics_aggregator.yaml
# The nodes name their status "<node>: <task>" as diagnostic_updater does ("tracker: tracking");
# the analyzers match "<any node name>: <task>" exactly, so a renamed node (-r
# __node:=front_tracker) stays in its group and another package's "camera: mapping mode" does not
# join it.
# A status not renewed within `timeout` seconds turns STALE (the nodes publish one a second).
analyzers:
  ros__parameters:
    path: Aggregation
    slam:
      type: diagnostic_aggregator/AnalyzerGroup
      path: SLAM
      analyzers:
        tracking:
          type: diagnostic_aggregator/GenericAnalyzer
          path: Tracking
          regex: ["[A-Za-z0-9_]+: tracking"]
          timeout: 5.0
        mapping:
          type: diagnostic_aggregator/GenericAnalyzer
          path: Mapping
          regex: ["[A-Za-z0-9_]+: mapping"]
          timeout: 5.0
        playback:
          type: diagnostic_aggregator/GenericAnalyzer
          path: Bag replay
          regex: ["[A-Za-z0-9_]+: playback"]
          timeout: 5.0
