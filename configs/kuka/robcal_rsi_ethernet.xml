<!-- RSI ethernet configuration for robcal's kuka-rsi driver (KR C4/C5, RSI 3.x / 4.x).
     Copy to C:\KRC\ROBOTER\Config\User\Common\SensorInterface\ and name it in the ETHERNET
     object's ConfigFile parameter (robcal_rsi.rsix / robcal_rsi.rsi, see rsi_context_notes.md).

     CONFIG: IP_NUMBER/PORT = the PC running robcal (its RSI interface, on a subnet different from
     the KLI); SENTYPE = the Sen Type the PC replies with (driver option sen_type, default ImFree);
     ONLYSEND FALSE: the robot expects an answer every cycle.
     SEND (robot -> PC), in this order, IPOC appended by RSI: RIst (actual Cartesian pose, in the
     program's $BASE/$TOOL: run with $TOOL = $NULLFRAME so it is the flange), RSol, AIPos, ASPos,
     Delay (late-packet count; keep it: the driver reads from its growth which reply came late,
     and continues the motion from the correction the controller held instead of skipping ahead).
     RECEIVE (PC -> robot): Stop (BOOL, HOLDON 0, wired to a Stop object in ExitMoveCorr mode),
     RKorr.X..C (DOUBLE, HOLDON 1, to POSCORR), AKorr.A1..A6 (DOUBLE, HOLDON 1, to AXISCORR).
     HOLDON="1" on the absolute corrections is essential: with 0 a single late packet resets the
     correction to zero, a jump back to the start pose (kuka_experimental PR #119).
     The driver sends Stop + RKorr (correction = "cartesian") or Stop + AKorr ("joint"). How RSI
     treats a RECEIVE element missing from every reply is [unconfirmed] (presumably held at its
     initial 0, as HOLDON 1 does): to be safe delete the AKorr (or RKorr) elements you do not use. -->
<ROOT>
  <CONFIG>
    <IP_NUMBER>192.168.10.20</IP_NUMBER>
    <PORT>49152</PORT>
    <SENTYPE>ImFree</SENTYPE>
    <ONLYSEND>FALSE</ONLYSEND>
  </CONFIG>
  <SEND>
    <ELEMENTS>
      <ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_RSol" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_ASPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL" />
    </ELEMENTS>
  </SEND>
  <RECEIVE>
    <ELEMENTS>
      <ELEMENT TAG="Stop" TYPE="BOOL" INDX="1" HOLDON="0" />
      <ELEMENT TAG="RKorr.X" TYPE="DOUBLE" INDX="2" HOLDON="1" />
      <ELEMENT TAG="RKorr.Y" TYPE="DOUBLE" INDX="3" HOLDON="1" />
      <ELEMENT TAG="RKorr.Z" TYPE="DOUBLE" INDX="4" HOLDON="1" />
      <ELEMENT TAG="RKorr.A" TYPE="DOUBLE" INDX="5" HOLDON="1" />
      <ELEMENT TAG="RKorr.B" TYPE="DOUBLE" INDX="6" HOLDON="1" />
      <ELEMENT TAG="RKorr.C" TYPE="DOUBLE" INDX="7" HOLDON="1" />
      <ELEMENT TAG="AKorr.A1" TYPE="DOUBLE" INDX="8" HOLDON="1" />
      <ELEMENT TAG="AKorr.A2" TYPE="DOUBLE" INDX="9" HOLDON="1" />
      <ELEMENT TAG="AKorr.A3" TYPE="DOUBLE" INDX="10" HOLDON="1" />
      <ELEMENT TAG="AKorr.A4" TYPE="DOUBLE" INDX="11" HOLDON="1" />
      <ELEMENT TAG="AKorr.A5" TYPE="DOUBLE" INDX="12" HOLDON="1" />
      <ELEMENT TAG="AKorr.A6" TYPE="DOUBLE" INDX="13" HOLDON="1" />
    </ELEMENTS>
  </RECEIVE>
</ROOT>
