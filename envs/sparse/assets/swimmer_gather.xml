<!--
  Gather arena for SparseSwimmerGather-v0: rllab's swimmer (vendor/mujoco_models/swimmer.xml)
  inside the walls that rllab's GatherEnv (rllab/envs/mujoco/gather/gather_env.py) adds, with
  activity_range 6: four boxes at distance activity_range + 1 = 7 from the centre, half sizes
  7.5 x 0.5 x 1. Swimmer parameters from rllab's swimmer.xml: three capsules of length 1 and
  radius 0.1 at density 1000, medium density 4000 and viscosity 0.1, joint range -100..100
  degrees, Euler steps of 0.001 s with frame_skip 50 (0.05 s control period), motor torque
  limits [-50, 50]. rllab's model used collision="predefined" (no contacts); here the walls do
  collide with the swimmer (contype 2 / conaffinity 2) and nothing else collides.
  The apple and bomb bodies are mocap markers for rendering only (no collisions); the
  environment places them and sinks collected ones below the floor. Apples are green (as
  rllab's green_ball.xml), bombs red.
-->
<mujoco model="sparse_swimmer_gather">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.001" density="4000" viscosity="0.1" integrator="Euler"/>
  <default>
    <geom contype="0" conaffinity="0" condim="1" rgba="0.8 0.6 0.4 1"/>
    <default class="swimmer">
      <geom type="capsule" size="0.1" density="1000" contype="2" conaffinity="0" condim="3"/>
    </default>
    <default class="wall">
      <geom type="box" contype="0" conaffinity="2" condim="3" rgba="0.8 0.9 0.8 1"/>
    </default>
    <default class="apple">
      <geom type="sphere" size="0.3" rgba="0.1 0.8 0.1 1"/>
    </default>
    <default class="bomb">
      <geom type="sphere" size="0.3" rgba="0.9 0.1 0.1 1"/>
    </default>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="1 1 1" rgb2="0.6 0.7 0.8" width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="20 20" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 10" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.1" size="40 40 0.1" material="grid"/>
    <geom name="wall_south" class="wall" pos="0 -7 0" size="7.5 0.5 1"/>
    <geom name="wall_north" class="wall" pos="0 7 0" size="7.5 0.5 1"/>
    <geom name="wall_west" class="wall" pos="-7 0 0" size="0.5 7.5 1"/>
    <geom name="wall_east" class="wall" pos="7 0 0" size="0.5 7.5 1"/>
    <body name="torso" pos="0 0 0">
      <joint name="slider1" type="slide" axis="1 0 0"/>
      <joint name="slider2" type="slide" axis="0 1 0"/>
      <joint name="rot" type="hinge" axis="0 0 1"/>
      <geom name="torso" class="swimmer" fromto="1.5 0 0 0.5 0 0"/>
      <body name="mid" pos="0.5 0 0">
        <joint name="rot2" type="hinge" axis="0 0 1" limited="true" range="-100 100"/>
        <geom name="mid" class="swimmer" fromto="0 0 0 -1 0 0"/>
        <body name="back" pos="-1 0 0">
          <joint name="rot3" type="hinge" axis="0 0 1" limited="true" range="-100 100"/>
          <geom name="back" class="swimmer" fromto="0 0 0 -1 0 0"/>
        </body>
      </body>
    </body>
    <body name="apple_0" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_1" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_2" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_3" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_4" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_5" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_6" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="apple_7" mocap="true" pos="0 0 -10"><geom class="apple"/></body>
    <body name="bomb_0" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_1" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_2" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_3" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_4" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_5" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_6" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
    <body name="bomb_7" mocap="true" pos="0 0 -10"><geom class="bomb"/></body>
  </worldbody>
  <actuator>
    <motor name="rot2" joint="rot2" ctrllimited="true" ctrlrange="-50 50"/>
    <motor name="rot3" joint="rot3" ctrllimited="true" ctrlrange="-50 50"/>
  </actuator>
</mujoco>
