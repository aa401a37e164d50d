<launch>
  <!-- The slam executable (tracker and mapper in one process sharing one map: the paper's full
       method) next to an RGB-D camera driver or a bag replay:
         ros2 launch hero_slam_ros slam.launch.xml color:=/camera/camera/color/image_raw \
           depth:=/camera/camera/aligned_depth_to_color/image_raw camera_info:=/camera/camera/color/camera_info
       The defaults are the topics `hero-slam convert` writes. The map (mesh.ply,
       keyframe_trajectory.txt) is saved into save_dir every 60 s and on shutdown. -->
  <arg name="params_file" default="$(find-pkg-share hero_slam_ros)/config/slam.yaml"
       description="parameters of both nodes (config/slam.yaml lists every one)"/>
  <arg name="color" default="/camera/color/image_raw" description="colour image topic"/>
  <arg name="depth" default="/camera/depth/image_raw" description="depth image topic, registered to the colour camera"/>
  <arg name="camera_info" default="/camera/color/camera_info" description="the colour camera's camera_info topic"/>
  <arg name="device" default="auto" description="torch device: auto, cpu, cuda or cuda:N"/>
  <arg name="save_dir" default="~/.ros/hero_slam" description="folder of the saved map"/>
  <arg name="use_sim_time" default="false" description="true when a bag is played with /clock"/>
  <!-- Ctrl-C: the mapper extracts and saves the mesh before it exits (seconds on a CPU), so
       launch waits longer than its default 5 s before escalating to SIGTERM. -->
  <let name="sigterm_timeout" value="60"/>
  <node pkg="hero_slam_ros" exec="slam" output="screen">
    <param from="$(var params_file)"/>
    <param name="device" value="$(var device)"/>
    <param name="save_dir" value="$(var save_dir)"/>
    <param name="use_sim_time" value="$(var use_sim_time)"/>
    <remap from="color/image" to="$(var color)"/>
    <remap from="depth/image" to="$(var depth)"/>
    <remap from="color/camera_info" to="$(var camera_info)"/>
  </node>
</launch>
