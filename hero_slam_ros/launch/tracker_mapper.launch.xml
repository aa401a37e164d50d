<launch>
  <!-- The tracker (feature_metric: no field, live rate on a CPU) and the mapper as two processes
       (the mapper lowers its CPU priority to its niceness parameter, 10, so the odometry comes first),
       the keyframes passed on the keyframe/... topics:
         ros2 launch hero_slam_ros tracker_mapper.launch.xml color:=... depth:=... camera_info:=...
       The map (mesh.ply, keyframe_trajectory.txt) is saved into save_dir every 60 s and on
       shutdown, the tracker's trajectory into save_dir/trajectory.txt. -->
  <arg name="tracker_params_file" default="$(find-pkg-share hero_slam_ros)/config/tracker.yaml"
       description="the tracker's parameters (config/tracker.yaml lists every one)"/>
  <arg name="mapper_params_file" default="$(find-pkg-share hero_slam_ros)/config/mapper.yaml"
       description="the mapper's parameters (config/mapper.yaml lists every one)"/>
  <arg name="color" default="/camera/color/image_raw" description="colour image topic"/>
  <arg name="depth" default="/camera/depth/image_raw" description="depth image topic, registered to the colour camera"/>
  <arg name="camera_info" default="/camera/color/camera_info" description="the colour camera's camera_info topic"/>
  <arg name="device" default="auto" description="the mapper's torch device: auto, cpu, cuda or cuda:N"/>
  <arg name="save_dir" default="~/.ros/hero_slam" description="folder of the saved map and trajectory"/>
  <arg name="use_sim_time" default="false" description="true when a bag is played with /clock"/>
  <let name="sigterm_timeout" value="60"/>
  <node pkg="hero_slam_ros" exec="tracker" output="screen">
    <param from="$(var tracker_params_file)"/>
    <param name="trajectory_path" value="$(var save_dir)/trajectory.txt"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <remap from="color/image" to="$(var color)"/>
    <remap from="depth/image" to="$(var depth)"/>
    <remap from="color/camera_info" to="$(var camera_info)"/>
  </node>
  <node pkg="hero_slam_ros" exec="mapper" output="screen">
    <param from="$(var mapper_params_file)"/>
    <param name="device" value="$(var device)"/>
    <param name="save_dir" value="$(var save_dir)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
  </node>
</launch>
