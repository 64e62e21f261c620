<?xml version='1.0' encoding='UTF-8'?>
<!-- PlotJuggler layout for the suite's topic contract (docs/topics.md); open a bag,
     then File > Load layout. Series names are PlotJuggler's: topic/field/...,
     a JointState's by joint name (topic/joint/position). -->
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="TVC rig" containers="1">
   <Container>
    <DockSplitter orientation="-" sizes="0.200000;0.200000;0.200000;0.200000;0.200000" count="5">
     <DockArea name="Position [m]">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="/tvc/resolver/actuator/position" color="#1f77b4"/>
       <curve name="/tvc/string_pot/pendulum/position" color="#d62728"/>
       <curve name="/tvc/position_command/vector/x" color="#2ca02c"/>
      </plot>
     </DockArea>
     <DockArea name="Velocity [m/s]">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="/tvc/resolver/actuator/velocity" color="#1f77b4"/>
      </plot>
     </DockArea>
     <DockArea name="Force [N]">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="/tvc/load_cell/wrench/force/x" color="#1f77b4"/>
       <curve name="/tvc/hammer/wrench/force/x" color="#d62728"/>
      </plot>
     </DockArea>
     <DockArea name="Motor current [A]: measured, command, DFF term">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="/tvc/motor_current/vector/x" color="#1f77b4"/>
       <curve name="/tvc/current_command/vector/x" color="#d62728"/>
       <curve name="/tvc/current_command/vector/y" color="#2ca02c"/>
      </plot>
     </DockArea>
     <DockArea name="Motor voltage [V]">
      <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
       <range left="0" right="1" top="1" bottom="-1"/>
       <limitY/>
       <curve name="/tvc/motor_voltage/vector/x" color="#1f77b4"/>
      </plot>
     </DockArea>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <customMathEquations/>
 <snippets/>
</root>
